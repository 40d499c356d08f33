#version 450 core
// Adaptive tessellation, evaluation stage: Phong tessellation (Boubekeur and Alexa, "Phong Tessellation",
// SIGGRAPH Asia 2008): the linear point projected onto each corner's tangent plane, those blended by the
// barycentrics, and that blended with the linear point by alpha = 3/4; the other attributes interpolated.
layout(triangles, equal_spacing, ccw) in;
uniform mat4 view_projection;
uniform float phong_alpha;
in vec3 c_position[];
in vec3 c_normal[];
in vec4 c_tangent[];
in vec2 c_uv[];
in vec3 c_sh0[];
in vec3 c_sh1[];
in vec3 c_sh2[];
out vec3 world_position;
out vec3 world_normal;
out vec4 world_tangent;
out vec2 uv;
out vec3 sh0;
out vec3 sh1;
out vec3 sh2;
vec3 onto_plane(vec3 p, int k) {
    vec3 n = normalize(c_normal[k]);
    return p - dot(p - c_position[k], n) * n;
}
void main() {
    vec3 b = gl_TessCoord;
    vec3 linear = b.x * c_position[0] + b.y * c_position[1] + b.z * c_position[2];
    vec3 phong = b.x * onto_plane(linear, 0) + b.y * onto_plane(linear, 1) + b.z * onto_plane(linear, 2);
    world_position = mix(linear, phong, phong_alpha);
    world_normal = b.x * c_normal[0] + b.y * c_normal[1] + b.z * c_normal[2];
    world_tangent = b.x * c_tangent[0] + b.y * c_tangent[1] + b.z * c_tangent[2];
    world_tangent.w = c_tangent[0].w;
    uv = b.x * c_uv[0] + b.y * c_uv[1] + b.z * c_uv[2];
    sh0 = b.x * c_sh0[0] + b.y * c_sh0[1] + b.z * c_sh0[2];
    sh1 = b.x * c_sh1[0] + b.y * c_sh1[1] + b.z * c_sh1[2];
    sh2 = b.x * c_sh2[0] + b.y * c_sh2[1] + b.z * c_sh2[2];
    gl_Position = view_projection * vec4(world_position, 1.0);
}
