#version 330
// Texel maps, pass 4: sum each texel's S x S supersamples of pass 3 (both targets), so
// only W x H texels travel back to the CPU instead of (S W) x (S H) samples. Sixteen
// float32 additions per texel (S = 4): relative error ~1e-7, far below the rasteriser's
// edge error.
uniform sampler2D u_density_normal;
uniform sampler2D u_position_coverage;
uniform int u_s;

layout(location = 0) out vec4 out_density_normal;
layout(location = 1) out vec4 out_position_coverage;

void main() {
    ivec2 base = ivec2(gl_FragCoord.xy) * u_s;
    vec4 a = vec4(0.0);
    vec4 b = vec4(0.0);
    for (int j = 0; j < u_s; ++j) {
        for (int i = 0; i < u_s; ++i) {
            ivec2 p = base + ivec2(i, j);
            a += texelFetch(u_density_normal, p, 0);
            b += texelFetch(u_position_coverage, p, 0);
        }
    }
    out_density_normal = a;
    out_position_coverage = b;
}
