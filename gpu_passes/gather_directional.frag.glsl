#version 330
// Kernel sums of the directional lightmaps (gpu_passes/directional_gather.py):
//   S(p) = sum_q w(q-p) values(q)
// over the neighbours q within p's radius N (u = dx^2 + dy^2 <= N^2 + N + 1/8, weight
// 1 - u / (N + 1/2)^2) on p's surface with a similar normal (the surface gather's UV
// neighbourhood); values are up to 4 layers of 4 channels, zero on invalid texels.
uniform isampler2D surface_id;   // 0 = no surface
uniform sampler2D geometry;      // rgb = unit normal, a = radius (0: skip this texel)
uniform sampler2DArray values;   // layer k: 4 channels of the values
uniform int layers;
uniform float normal_threshold;
uniform bool strict_normals;

layout(location = 0) out vec4 sum0;
layout(location = 1) out vec4 sum1;
layout(location = 2) out vec4 sum2;
layout(location = 3) out vec4 sum3;

#include "gather_uv_neighbour.glsl"

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    int id = texelFetch(surface_id, p, 0).r;
    vec4 gp = texelFetch(geometry, p, 0);
    int radius = int(gp.a + 0.5);
    vec4 acc[4] = vec4[4](vec4(0.0), vec4(0.0), vec4(0.0), vec4(0.0));
    if (id != 0 && radius > 0) {
        for (int dy = -radius; dy <= radius; ++dy) {
            for (int dx = -radius; dx <= radius; ++dx) {
                float w = uv_neighbour_weight(p, ivec2(dx, dy), id, gp.rgb, radius);
                if (w < 0.0) continue;
                for (int k = 0; k < layers; ++k)
                    acc[k] += w * texelFetch(values, ivec3(p + ivec2(dx, dy), k), 0);
            }
        }
    }
    sum0 = acc[0];
    sum1 = acc[1];
    sum2 = acc[2];
    sum3 = acc[3];
}
