#version 330
// Texel maps: draw a triangle at its place in the lightmap. in_pt is the corner in
// supersample units of the whole image; u_tile = (origin x, origin y, width, height) of
// the tile being rendered, in the same units, so large images render tile by tile.
uniform vec4 u_tile;

in vec2 in_pt;
in vec3 in_normal;
in vec3 in_position;
in float in_density;  // world m^2 per supersample, constant over the triangle
in float in_id;

out vec3 v_normal;
out vec3 v_position;
flat out float v_density;
flat out float v_id;

void main() {
    vec2 clip = (in_pt - u_tile.xy) / u_tile.zw * 2.0 - 1.0;
    gl_Position = vec4(clip, 0.0, 1.0);
    v_normal = in_normal;
    v_position = in_position;
    v_density = in_density;
    v_id = in_id;
}
