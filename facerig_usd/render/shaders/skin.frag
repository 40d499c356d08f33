#version 450 core
// The skin's diffuse light, by one of three approximations of subsurface scattering (the talk's Part 4):
//   mode 0, Lambert: the detail normal's cosine;
//   mode 1, the one-pass blend lerp(DiffN, DiffG, ColorRatio) per channel (HLSL lerp is GLSL mix; its mirror is
//           the same blend with 1 - ColorRatio);
//   mode 2, texture-space diffusion: ColorRatio of the detail normal's light (the profile's narrowest Gaussian)
//           plus the rest from the blurred UV lightmap (d'Eon and Luebke, GPU Gems 3 ch. 14).
// And the boundary's specular reflection (specular_mode 1: added, 2: alone): the rough dielectric of the Mitsuba
// reference, a GGX microfacet BRDF (Walter, Marschner, Li and Torrance, "Microfacet Models for Refraction through
// Rough Surfaces", EGSR 2007: D, the separable Smith G1 G1, the unpolarised Fresnel of the dielectric at the
// half vector), under the same lights and visibility as the diffuse, so an unshadowed light's highlight in a
// crevice (the talk's "powdered doughnut") is dimmed by the SH visibility as its diffuse is; and masked by the
// ambient occlusion map where one is given (the talk's "AO: use as specular mask").
#include "skin_lighting.glsl"
uniform int mode;
uniform vec3 color_ratio;
uniform vec3 reflectance;                 // the medium's diffuse reflectance: albedo map * this
uniform sampler2D albedo_map;             // linear; with use_pca[0] the diffuse basis's mean (its regular map)
uniform sampler2D blurred_irradiance;     // mode 2: rgb irradiance, a coverage
uniform int specular_mode;                // 0: the diffuse alone, 1: diffuse and specular, 2: the specular alone
uniform vec3 camera_position;
uniform float roughness;                  // GGX alpha
uniform float ior;                        // the skin's index of refraction (outside: 1)
uniform sampler2D specular_mask;          // r: the AO map
uniform int use_specular_mask;
layout(location = 0) out vec4 colour;
layout(location = 1) out vec4 material;   // r: 1 on the eyes, 0 on the skin
const float PI = 3.14159265358979;

vec3 albedo_at(vec2 at) {
    vec3 albedo = texture(albedo_map, at).rgb;
    return use_pca[0] != 0 ? albedo + pca_change(0, pca_diffuse_basis, pca_diffuse_masks, at) : albedo;
}

float fresnel_dielectric(float cos_i, float eta) {
    float sin2_t = (1.0 - cos_i * cos_i) / (eta * eta);
    if (sin2_t >= 1.0) return 1.0;
    float cos_t = sqrt(1.0 - sin2_t);
    float rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t);
    float rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t);
    return 0.5 * (rs * rs + rp * rp);
}

float ggx_distribution(float nh, float a) {
    float a2 = a * a;
    float d = nh * nh * (a2 - 1.0) + 1.0;
    return a2 / (PI * d * d);
}

float smith_g1(float cos_v, float a) {
    float c2 = max(cos_v * cos_v, 1e-8);
    return 2.0 / (1.0 + sqrt(1.0 + a * a * (1.0 - c2) / c2));
}

// Radiance the boundary reflects towards v of light of irradiance e (on a surface facing it) from l.
float specular_reflection(vec3 n, vec3 v, vec3 l) {
    float nl = dot(n, l), nv = dot(n, v);
    if (nl <= 0.0 || nv <= 0.0) return 0.0;
    vec3 h = normalize(l + v);
    float brdf = fresnel_dielectric(clamp(dot(v, h), 0.0, 1.0), ior) * ggx_distribution(max(dot(n, h), 0.0), roughness)
               * smith_g1(nl, roughness) * smith_g1(nv, roughness) / (4.0 * nl * nv);
    return brdf * nl;
}

void main() {
    vec3 geometry = normalize(world_normal);
    vec3 detail = detail_normal(geometry);
    vec3 diffuse_detail = vec3(0.0);
    vec3 diffuse_geometry = vec3(0.0);
    vec3 specular = vec3(0.0);
    vec3 v = normalize(camera_position - world_position);
    for (int i = 0; i < LIGHTS; ++i) {
        vec3 l, e; float visibility;
        light_terms(i, geometry, l, e, visibility);
        diffuse_detail += e * visibility * max(dot(detail, l), 0.0);
        diffuse_geometry += e * visibility * max(dot(geometry, l), 0.0);
        if (specular_mode != 0) specular += e * visibility * specular_reflection(geometry, v, l);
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
    if (use_specular_mask != 0) specular *= texture(specular_mask, uv).r;
    vec3 diffuse = specular_mode == 2 ? vec3(0.0) : albedo_at(uv) * reflectance * light / PI;
    colour = vec4(diffuse + specular, 1.0);
    material = vec4(0.0);
}
