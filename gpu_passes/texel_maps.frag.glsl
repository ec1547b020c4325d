#version 330
// Texel maps, pass 1 (additive blending): per supersample, the world area it stands for
// and area-weighted normal and position, plus a count for coverage. Dividing the block
// sums by the summed density gives area-weighted means per texel.
in vec3 v_normal;
in vec3 v_position;
flat in float v_density;

layout(location = 0) out vec4 out_density_normal;
layout(location = 1) out vec4 out_position_coverage;

void main() {
    // The interpolated normal is not renormalised here: the per-texel sum is normalised
    // once at the end, as the numpy reference does.
    out_density_normal = vec4(v_density, v_density * v_normal);
    out_position_coverage = vec4(v_density * v_position, 1.0);
}
