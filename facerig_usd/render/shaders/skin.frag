#version 450 core
// The skin's diffuse light, by one of three approximations of subsurface scattering (the talk's Part 4):
//   mode 0, Lambert: the detail normal's cosine;
//   mode 1, the one-pass blend lerp(DiffN, DiffG, ColorRatio) per channel (HLSL lerp is GLSL mix; its mirror is
//           the same blend with 1 - ColorRatio);
//   mode 2, texture-space diffusion: ColorRatio of the detail normal's light (the profile's narrowest Gaussian)
//           plus the rest from the blurred UV lightmap (d'Eon and Luebke, GPU Gems 3 ch. 14).
#include "skin_lighting.glsl"
uniform int mode;
uniform vec3 color_ratio;
uniform vec3 reflectance;                 // the medium's diffuse reflectance: albedo map * this
uniform sampler2D albedo_map;             // linear; with use_pca[0] the diffuse basis's mean (its regular map)
uniform sampler2D blurred_irradiance;     // mode 2: rgb irradiance, a coverage
layout(location = 0) out vec4 colour;
layout(location = 1) out vec4 material;   // r: 1 on the eyes, 0 on the skin
const float PI = 3.14159265358979;

vec3 albedo_at(vec2 at) {
    vec3 albedo = texture(albedo_map, at).rgb;
    return use_pca[0] != 0 ? albedo + pca_change(0, pca_diffuse_basis, pca_diffuse_masks, at) : albedo;
}

void main() {
    vec3 geometry = normalize(world_normal);
    vec3 detail = detail_normal(geometry);
    vec3 diffuse_detail = vec3(0.0);
    vec3 diffuse_geometry = vec3(0.0);
    for (int i = 0; i < LIGHTS; ++i) {
        vec3 l, e; float visibility;
        light_terms(i, geometry, l, e, visibility);
        diffuse_detail += e * visibility * max(dot(detail, l), 0.0);
        diffuse_geometry += e * visibility * max(dot(geometry, l), 0.0);
    }
    diffuse_detail += ambient_irradiance(detail);
    diffuse_geometry += ambient_irradiance(geometry);
    vec3 light;
    if (mode == 0) {
        light = diffuse_detail;
    } else if (mode == 1) {
        light = mix(diffuse_detail, diffuse_geometry, color_ratio);
    } else {
        vec4 blurred = texture(blurred_irradiance, uv);
        vec3 spread = blurred.a > 1e-4 ? blurred.rgb : diffuse_detail;
        light = color_ratio * diffuse_detail + (1.0 - color_ratio) * spread;
    }
    colour = vec4(albedo_at(uv) * reflectance * light / PI, 1.0);
    material = vec4(0.0);
}
