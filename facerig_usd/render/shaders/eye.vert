#version 450 core
// An eyeball: world-space position and the fitted sphere's normal, passed on to eye.frag.
uniform mat4 view_projection;
in vec3 in_position;
in vec3 in_normal;
out vec3 world_position;
out vec3 world_normal;
void main() {
    world_position = in_position;
    world_normal = in_normal;
    gl_Position = view_projection * vec4(in_position, 1.0);
}
