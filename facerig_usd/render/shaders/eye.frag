#version 450 core
// The eyes (the talk's Part 4, "Eyes"): Lambert under the four lights, the shadowed one through the shadow map,
// the others and the uniform environment dimmed by the eye's ambient occlusion baked in lat-long space around
// the eyeball ("Eyes: Big thing: AO"), rebuilt for the frame from its PCA components on the CPU. The albedo is in the same lat-long
// space, looked up by the direction from the eye's centre, as the occlusion is.
#include "lights.glsl"
uniform vec3 eye_centre;
uniform sampler2D eye_albedo;             // linear, lat-long, gazing along +z
uniform sampler2D eye_occlusion;          // lat-long AO of this eye, 1 open
uniform int use_eye_ao;
in vec3 world_position;
in vec3 world_normal;
layout(location = 0) out vec4 colour;
layout(location = 1) out vec4 material;   // r: 1 on the eyes, 0 on the skin
const float PI = 3.14159265358979;

vec2 latlong(vec3 d) {
    return vec2(atan(d.x, d.z) / (2.0 * PI) + 0.5, asin(clamp(d.y, -1.0, 1.0)) / PI + 0.5);
}

void main() {
    vec3 n = normalize(world_normal);
    vec2 at = latlong(normalize(world_position - eye_centre));
    float ao = use_eye_ao != 0 ? texture(eye_occlusion, at).r : 1.0;
    vec3 light = vec3(0.0);
    for (int i = 0; i < LIGHTS; ++i) {
        vec3 to_light = light_position[i] - world_position;
        float d2 = dot(to_light, to_light);
        vec3 l = to_light * inversesqrt(d2);
        float visibility = light_shadowed[i] != 0 ? shadow_visibility(world_position) : ao;
        light += light_intensity[i] / d2 * visibility * max(dot(n, l), 0.0);
    }
    light += ambient * PI * ao;           // the sky the lids and the socket leave open
    colour = vec4(texture(eye_albedo, at).rgb * light / PI, 1.0);
    material = vec4(1.0, 0.0, 0.0, 1.0);
}
