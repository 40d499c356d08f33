#version 450 core
// Adaptive tessellation, control stage: each edge's factor from the weights of its two end vertices only
// (max is commutative), so the two triangles that share an edge split it alike and no crack opens.
layout(vertices = 3) out;
uniform float max_level;
in vec3 v_position[];
in vec3 v_normal[];
in vec4 v_tangent[];
in vec2 v_uv[];
in vec3 v_sh0[];
in vec3 v_sh1[];
in vec3 v_sh2[];
in float v_weight[];
out vec3 c_position[];
out vec3 c_normal[];
out vec4 c_tangent[];
out vec2 c_uv[];
out vec3 c_sh0[];
out vec3 c_sh1[];
out vec3 c_sh2[];
float edge_level(int a, int b) { return 1.0 + (max_level - 1.0) * max(v_weight[a], v_weight[b]); }
void main() {
    c_position[gl_InvocationID] = v_position[gl_InvocationID];
    c_normal[gl_InvocationID] = v_normal[gl_InvocationID];
    c_tangent[gl_InvocationID] = v_tangent[gl_InvocationID];
    c_uv[gl_InvocationID] = v_uv[gl_InvocationID];
    c_sh0[gl_InvocationID] = v_sh0[gl_InvocationID];
    c_sh1[gl_InvocationID] = v_sh1[gl_InvocationID];
    c_sh2[gl_InvocationID] = v_sh2[gl_InvocationID];
    if (gl_InvocationID == 0) {
        // outer level k is the edge opposite corner k
        gl_TessLevelOuter[0] = edge_level(1, 2);
        gl_TessLevelOuter[1] = edge_level(2, 0);
        gl_TessLevelOuter[2] = edge_level(0, 1);
        gl_TessLevelInner[0] = max(gl_TessLevelOuter[0], max(gl_TessLevelOuter[1], gl_TessLevelOuter[2]));
    }
}
