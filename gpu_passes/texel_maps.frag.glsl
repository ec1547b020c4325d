#version 330
// Texel maps, pass 3 (additive blending): per supersample, the world area it stands for
// and area-weighted normal and position, plus a count for coverage. Dividing the block
// sums by the summed density gives area-weighted means per texel. Only the samples of
// the texel's owner (pass 2) count: a texel shared by two islands is one island's.
uniform sampler2D u_owner;  // per texel of the tile
uniform int u_s;

in vec3 v_normal;
in vec3 v_position;
flat in float v_density;
flat in float v_id;

layout(location = 0) out vec4 out_density_normal;
layout(location = 1) out vec4 out_position_coverage;

void main() {
    if (texelFetch(u_owner, ivec2(gl_FragCoord.xy) / u_s, 0).r != v_id) discard;
    // The interpolated normal is not renormalised here: the per-texel sum is normalised
    // once at the end, as the numpy reference does.
    out_density_normal = vec4(v_density, v_density * v_normal);
    out_position_coverage = vec4(v_density * v_position, 1.0);
}
