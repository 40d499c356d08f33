// The demo's four point lights and the one shadow map (the talk: 4 lights, one of them shadowed), shared by the
// skin's and the eyes' fragment shaders.
const int LIGHTS = 4;
uniform vec3 light_position[LIGHTS];
uniform vec3 light_intensity[LIGHTS];     // W/sr: irradiance at distance d is intensity / d^2
uniform int light_shadowed[LIGHTS];
uniform mat4 shadow_matrix;               // world -> the shadowed light's clip space
uniform sampler2D shadow_map;
uniform float shadow_bias;
uniform vec3 ambient;                     // radiance of a uniform environment (a sky), 0: none

float shadow_visibility(vec3 position) {
    vec4 clip = shadow_matrix * vec4(position, 1.0);
    vec3 p = clip.xyz / clip.w * 0.5 + 0.5;
    if (p.x <= 0.0 || p.x >= 1.0 || p.y <= 0.0 || p.y >= 1.0 || p.z >= 1.0) return 1.0;
    vec2 texel = 1.0 / vec2(textureSize(shadow_map, 0));
    float lit = 0.0;
    for (int i = -1; i <= 1; ++i)       // 3x3 percentage-closer filtering
        for (int j = -1; j <= 1; ++j)
            lit += (p.z - shadow_bias <= texture(shadow_map, p.xy + vec2(i, j) * texel).r) ? 1.0 : 0.0;
    return lit / 9.0;
}
