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
uniform sampler2D albedo_map;             // linear; with use_pca the PCA basis's mean (its regular map)
uniform sampler2D blurred_irradiance;     // mode 2: rgb irradiance, a coverage
// The talk's "Reconstruction": inside the zoom window the frame's diffuse is mean + sum_r mask_r sum_k w[c, r, k]
// basis_k, with the frame's regional PCA weights (FaceRigTextureWeights) as constants.
const int PCA_REGIONS = 8;
const int PCA_COMPONENTS = 16;
uniform int use_pca;
uniform sampler2DArray pca_basis;         // one layer per component, dequantised
uniform sampler2DArray pca_masks;         // one layer per region
uniform vec4 pca_window;                  // (u0, v0, u1, v1)
uniform int pca_components;
uniform int pca_regions;
uniform float pca_weights[3 * PCA_REGIONS * PCA_COMPONENTS];   // [(c * regions + r) * components + k]
out vec4 colour;
const float PI = 3.14159265358979;

vec3 albedo_at(vec2 at) {
    vec3 albedo = texture(albedo_map, at).rgb;
    if (use_pca == 0) return albedo;
    vec2 z = (at - pca_window.xy) / (pca_window.zw - pca_window.xy);
    if (any(lessThan(z, vec2(0.0))) || any(greaterThan(z, vec2(1.0)))) return albedo;
    float mask[PCA_REGIONS];
    for (int r = 0; r < pca_regions; ++r) mask[r] = texture(pca_masks, vec3(z, float(r))).r;
    vec3 change = vec3(0.0);
    for (int k = 0; k < pca_components; ++k) {
        float b = texture(pca_basis, vec3(z, float(k))).r;
        for (int r = 0; r < pca_regions; ++r)
            for (int c = 0; c < 3; ++c)
                change[c] += pca_weights[(c * pca_regions + r) * pca_components + k] * mask[r] * b;
    }
    return albedo + change;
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
}
