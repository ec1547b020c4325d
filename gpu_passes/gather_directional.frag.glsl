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

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    ivec2 size = textureSize(surface_id, 0);
    int id = texelFetch(surface_id, p, 0).r;
    vec4 gp = texelFetch(geometry, p, 0);
    int radius = int(gp.a + 0.5);
    vec4 acc[4] = vec4[4](vec4(0.0), vec4(0.0), vec4(0.0), vec4(0.0));
    if (id != 0 && radius > 0) {
        vec3 n = gp.rgb;
        float r2 = (float(radius) + 0.5) * (float(radius) + 0.5);
        float reach = float(radius * radius + radius) + 0.125;
        for (int dy = -radius; dy <= radius; ++dy) {
            for (int dx = -radius; dx <= radius; ++dx) {
                float u = float(dx * dx + dy * dy);
                ivec2 q = p + ivec2(dx, dy);
                if (u > reach || any(lessThan(q, ivec2(0))) || any(greaterThanEqual(q, size)))
                    continue;
                if (texelFetch(surface_id, q, 0).r != id) continue;
                vec3 nq = texelFetch(geometry, q, 0).rgb;
                bool same = all(equal(nq, n));
                if (!same && (strict_normals || dot(n, nq) < normal_threshold)) continue;
                float w = 1.0 - u / r2;
                for (int k = 0; k < layers; ++k)
                    acc[k] += w * texelFetch(values, ivec3(q, k), 0);
            }
        }
    }
    sum0 = acc[0];
    sum1 = acc[1];
    sum2 = acc[2];
    sum3 = acc[3];
}
