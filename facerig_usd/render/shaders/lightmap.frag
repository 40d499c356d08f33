#version 450 core
// Texture-space diffusion, pass 1: the irradiance of the detail normal at each skin texel (alpha: covered).
#include "skin_lighting.glsl"
out vec4 irradiance_out;
void main() {
    vec3 geometry = normalize(world_normal);
    vec3 detail = detail_normal(geometry);
    vec3 total = vec3(0.0);
    for (int i = 0; i < LIGHTS; ++i) {
        vec3 l, e; float visibility;
        light_terms(i, geometry, l, e, visibility);
        total += e * visibility * max(dot(detail, l), 0.0);
    }
    irradiance_out = vec4(total + ambient_irradiance(detail), 1.0);
}
