#version 450 core
// Adaptive tessellation, vertex stage: the skin's attributes handed to the tessellation control stage, with the
// vertex's tessellation weight from the silhouette: 1 where the surface is seen edge-on, 0 where it faces the
// camera (|n.v| above silhouette_band), 1 on the mesh's open border (an edge of the image's silhouette too:
// the eyelids' and lips' rims, the neck), or 1 everywhere when tessellate_everywhere is set.
uniform vec3 eye;
uniform float silhouette_band;
uniform int tessellate_everywhere;
in vec3 in_position;
in vec3 in_normal;
in vec4 in_tangent;
in vec2 in_uv;
in vec3 in_sh0;
in vec3 in_sh1;
in vec3 in_sh2;
in float in_border;
out vec3 v_position;
out vec3 v_normal;
out vec4 v_tangent;
out vec2 v_uv;
out vec3 v_sh0;
out vec3 v_sh1;
out vec3 v_sh2;
out float v_weight;
void main() {
    v_position = in_position;
    v_normal = in_normal;
    v_tangent = in_tangent;
    v_uv = in_uv;
    v_sh0 = in_sh0; v_sh1 = in_sh1; v_sh2 = in_sh2;
    float facing = abs(dot(normalize(in_normal), normalize(eye - in_position)));
    v_weight = tessellate_everywhere != 0 ? 1.0 : max(in_border, clamp(1.0 - facing / silhouette_band, 0.0, 1.0));
}
