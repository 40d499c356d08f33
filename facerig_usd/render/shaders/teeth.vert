#version 450 core
// The teeth: world-space position, normal and the frame's AO per vertex, passed on to teeth.frag.
uniform mat4 view_projection;
in vec3 in_position;
in vec3 in_normal;
in float in_ao;
out vec3 world_position;
out vec3 world_normal;
out float occlusion;
void main() {
    world_position = in_position;
    world_normal = in_normal;
    occlusion = in_ao;
    gl_Position = view_projection * vec4(in_position, 1.0);
}
