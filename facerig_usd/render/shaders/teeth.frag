#version 450 core
// The teeth (the talk's Part 4, "Teeth: Big thing: AO"): Lambert under the four lights, the shadowed one through
// the shadow map, the others and the uniform environment dimmed by the teeth's AO from a light in front ("AO
// based on light source in front"), rebuilt per vertex for the frame from its PCA components on the CPU.
#include "lights.glsl"
uniform vec3 teeth_albedo;                // linear
uniform int use_teeth_ao;
in vec3 world_position;
in vec3 world_normal;
in float occlusion;
layout(location = 0) out vec4 colour;
layout(location = 1) out vec4 material;   // g: 1 on the teeth
const float PI = 3.14159265358979;

void main() {
    vec3 n = normalize(world_normal);
    float ao = use_teeth_ao != 0 ? clamp(occlusion, 0.0, 1.0) : 1.0;
    vec3 light = vec3(0.0);
    for (int i = 0; i < LIGHTS; ++i) {
        vec3 to_light = light_position[i] - world_position;
        float d2 = dot(to_light, to_light);
        vec3 l = to_light * inversesqrt(d2);
        float visibility = light_shadowed[i] != 0 ? shadow_visibility(world_position) : ao;
        light += light_intensity[i] / d2 * visibility * max(dot(n, l), 0.0);
    }
    light += ambient * PI * ao;
    colour = vec4(teeth_albedo * light / PI, 1.0);
    material = vec4(0.0, 1.0, 0.0, 1.0);
}
