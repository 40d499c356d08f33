#version 450 core
// The skin's vertex stage: world-space position, smooth normal, MikkTSpace tangent (w: bitangent sign), rig UV and
// the vertex's SH visibility (9 coefficients, Ramamoorthi-Hanrahan order), passed on to skin.frag; with uv_space
// the mesh is drawn at its UVs instead, so each texel of a lightmap is a point of skin (texture-space diffusion).
uniform mat4 view_projection;
uniform int uv_space;
in vec3 in_position;
in vec3 in_normal;
in vec4 in_tangent;
in vec2 in_uv;
in vec3 in_sh0;
in vec3 in_sh1;
in vec3 in_sh2;
out vec3 world_position;
out vec3 world_normal;
out vec4 world_tangent;
out vec2 uv;
out vec3 sh0;
out vec3 sh1;
out vec3 sh2;
void main() {
    world_position = in_position;
    world_normal = in_normal;
    world_tangent = in_tangent;
    uv = in_uv;
    sh0 = in_sh0; sh1 = in_sh1; sh2 = in_sh2;
    gl_Position = uv_space != 0 ? vec4(in_uv * 2.0 - 1.0, 0.0, 1.0) : view_projection * vec4(in_position, 1.0);
}
