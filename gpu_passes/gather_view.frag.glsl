#version 330
// The paper's view-dependent gather (eq. 2), microfacet lobe (gpu_passes/view_gather.py):
//   L_spec(p) = sum_q w(q-p) sum_k Phi_qk f_spec(w_qk, v_p) / sum_q w(q-p) A(q)
// over the neighbours q within p's radius N (u = dx^2 + dy^2 <= N^2 + N + 1/8, weight
// 1 - u / (N + 1/2)^2) on p's surface with a similar normal; f_spec = D G F / (4 nl nv),
// GGX, separable Smith G, Schlick F = F0 + (F90 - F0)(1 - v.h)^5, at p's normal.
uniform isampler2D surface_id;   // 0 = no surface
uniform sampler2D geometry;      // rgb = unit normal, a = texel area (0: invalid)
uniform sampler2D eye_radius;    // rgb = unit direction to the eye, a = radius (0: skip)
uniform sampler2D fresnel0;      // rgb = F0, a = GGX alpha
uniform sampler2D fresnel90;     // rgb = F90
uniform sampler2DArray photon_power;  // layer k: rgb = reservoir k's photon power (W)
uniform sampler2DArray photon_dir;    // layer k: rgb = its unit incoming direction
uniform int reservoirs;
uniform float normal_threshold;
uniform bool strict_normals;

out vec4 radiance;

#include "gather_uv_neighbour.glsl"

const float PI = 3.14159265358979;

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    int id = texelFetch(surface_id, p, 0).r;
    vec4 er = texelFetch(eye_radius, p, 0);
    int radius = int(er.a + 0.5);
    if (id == 0 || radius <= 0) {
        radiance = vec4(0.0);
        return;
    }
    vec3 n = texelFetch(geometry, p, 0).rgb;
    vec3 v = er.rgb;
    float nv = dot(n, v);
    vec4 f0a = texelFetch(fresnel0, p, 0);
    vec3 f0 = f0a.rgb;
    vec3 f90 = texelFetch(fresnel90, p, 0).rgb;
    float a2 = f0a.a * f0a.a;
    float nv_ = max(nv, 1e-8);
    float g1v = 2.0 * nv_ / (nv_ + sqrt(a2 + (1.0 - a2) * nv_ * nv_));
    vec3 num = vec3(0.0);
    float den = 0.0;
    for (int dy = -radius; dy <= radius; ++dy) {
        for (int dx = -radius; dx <= radius; ++dx) {
            float w = uv_neighbour_weight(p, ivec2(dx, dy), id, n, radius);
            if (w < 0.0) continue;
            ivec2 q = p + ivec2(dx, dy);
            vec4 g = texelFetch(geometry, q, 0);
            den += w * g.a;
            if (g.a <= 0.0 || nv <= 0.0) continue;
            for (int k = 0; k < reservoirs; ++k) {
                ivec3 s = ivec3(q, k);
                vec3 phi = texelFetch(photon_power, s, 0).rgb;
                vec3 l = texelFetch(photon_dir, s, 0).rgb;
                float nl = dot(n, l);
                if (nl <= 0.0 || (phi.r + phi.g + phi.b) <= 0.0) continue;
                vec3 h = normalize(l + v);
                float nh = clamp(dot(n, h), 0.0, 1.0);
                float vh = clamp(dot(v, h), 0.0, 1.0);
                float t = nh * nh * (a2 - 1.0) + 1.0;
                float d = a2 / (PI * t * t);
                float g1l = 2.0 * nl / (nl + sqrt(a2 + (1.0 - a2) * nl * nl));
                float c = 1.0 - vh;
                float c5 = c * c * c * c * c;
                vec3 f = f0 + (f90 - f0) * c5;
                num += w * phi * f * (d * g1l * g1v / (4.0 * nl * nv_));
            }
        }
    }
    radiance = den > 0.0 ? vec4(num / den, 1.0) : vec4(0.0);
}
