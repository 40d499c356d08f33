// Shared by skin.frag and lightmap.frag (inserted after their #version line): four point lights, one shadow
// map, the SH visibility of the unshadowed lights, and the detail normal decoded as MikkTSpace shaders do.
#include "lights.glsl"
uniform int use_shao;                     // unshadowed lights dimmed by the vertex's SH visibility
uniform sampler2D normal_map;             // tangent space, 0.5 n + 0.5; with use_pca[1] the normal basis's mean
uniform int use_normal_map;

// The talk's "Reconstruction": inside a basis's zoom window a frame's map is mean + sum_r mask_r sum_k w[c, r, k]
// basis_k, the frame's regional PCA weights (FaceRigTextureWeights) as constants; set 0 the diffuse, 1 the normal.
const int PCA_REGIONS = 8;
const int PCA_COMPONENTS = 16;
uniform int use_pca[2];
uniform sampler2DArray pca_diffuse_basis; // one layer per component, dequantised
uniform sampler2DArray pca_diffuse_masks; // one layer per region
uniform sampler2DArray pca_normal_basis;
uniform sampler2DArray pca_normal_masks;
uniform vec4 pca_window[2];               // (u0, v0, u1, v1)
uniform int pca_components[2];
uniform int pca_regions[2];
uniform float pca_weights[2 * 3 * PCA_REGIONS * PCA_COMPONENTS];   // [set][(c * regions + r) * components + k]

vec3 pca_change(int set, sampler2DArray basis, sampler2DArray masks, vec2 at) {
    vec4 window = pca_window[set];
    vec2 z = (at - window.xy) / (window.zw - window.xy);
    if (any(lessThan(z, vec2(0.0))) || any(greaterThan(z, vec2(1.0)))) return vec3(0.0);
    int regions = pca_regions[set];
    int components = pca_components[set];
    int offset = set * 3 * PCA_REGIONS * PCA_COMPONENTS;
    float mask[PCA_REGIONS];
    for (int r = 0; r < regions; ++r) mask[r] = texture(masks, vec3(z, float(r))).r;
    vec3 change = vec3(0.0);
    for (int k = 0; k < components; ++k) {
        float b = texture(basis, vec3(z, float(k))).r;
        for (int r = 0; r < regions; ++r)
            for (int c = 0; c < 3; ++c)
                change[c] += pca_weights[offset + (c * regions + r) * components + k] * mask[r] * b;
    }
    return change;
}

in vec3 world_position;
in vec3 world_normal;
in vec4 world_tangent;
in vec2 uv;
in vec3 sh0;
in vec3 sh1;
in vec3 sh2;

vec3 detail_normal(vec3 geometry) {
    if (use_normal_map == 0) return geometry;
    vec3 t = world_tangent.xyz;
    vec3 b = world_tangent.w * cross(world_normal, t);
    vec3 texel = texture(normal_map, uv).xyz;
    if (use_pca[1] != 0) texel += pca_change(1, pca_normal_basis, pca_normal_masks, uv);
    vec3 n = texel * 2.0 - 1.0;
    return normalize(n.x * t + n.y * b + n.z * world_normal);
}

// SH visibility towards l over what an open plane at the normal n would see (0.5 + 0.75 cos at order 2), so an
// unoccluded vertex keeps the whole light (the talk's SH ambient occlusion, used as a per-light shadow term).
float sh_visibility(vec3 l, vec3 n) {
    float v = 0.282095 * sh0.x
            + 0.488603 * (sh0.y * l.y + sh0.z * l.z + sh1.x * l.x)
            + 1.092548 * (sh1.y * l.x * l.y + sh1.z * l.y * l.z + sh2.y * l.x * l.z)
            + 0.315392 * sh2.x * (3.0 * l.z * l.z - 1.0)
            + 0.546274 * sh2.z * (l.x * l.x - l.y * l.y);
    float open_plane = 0.5 + 0.75 * dot(n, l);
    return clamp(v / max(open_plane, 1e-3), 0.0, 1.0);
}

// The uniform environment's irradiance at the normal n: with SH-AO the vertex's visibility convolved with the
// cosine lobe (Ramamoorthi and Hanrahan's A_l = pi, 2 pi / 3, pi / 4), what a sky the surroundings hide leaves;
// without it the whole upper hemisphere, pi.
vec3 ambient_irradiance(vec3 n) {
    if (use_shao == 0) return ambient * 3.14159265358979;
    float e = 3.14159265358979 * 0.282095 * sh0.x
            + 2.09439510239320 * 0.488603 * (sh0.y * n.y + sh0.z * n.z + sh1.x * n.x)
            + 0.78539816339745 * (1.092548 * (sh1.y * n.x * n.y + sh1.z * n.y * n.z + sh2.y * n.x * n.z)
                                  + 0.315392 * sh2.x * (3.0 * n.z * n.z - 1.0)
                                  + 0.546274 * sh2.z * (n.x * n.x - n.y * n.y));
    return ambient * max(e, 0.0);
}

// Each light's irradiance on a surface facing it and its visibility (shadow map, SH visibility or none).
void light_terms(int i, vec3 geometry, out vec3 direction, out vec3 irradiance, out float visibility) {
    vec3 to_light = light_position[i] - world_position;
    float d2 = dot(to_light, to_light);
    direction = to_light * inversesqrt(d2);
    irradiance = light_intensity[i] / d2;
    if (light_shadowed[i] != 0) visibility = shadow_visibility(world_position);
    else if (use_shao != 0) visibility = sh_visibility(direction, geometry);
    else visibility = 1.0;
}
