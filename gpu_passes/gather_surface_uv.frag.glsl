// The surface gather, pass 1: the paper's loop over the (2N+1)^2 texel neighbourhood in
// the lightmap, same surface id, similar normal; rings of growing Chebyshev radius, so a
// texel stops as soon as its radius is chosen (bins 0..K are complete after ring K).
// A texel whose chosen kernel reaches beyond its own island (an empty texel, another
// island, the image edge) for more than CUT_SHARE of its weight is flagged: pass 2
// gathers it again in world space, across the UV seam (below that share the kernel keeps
// nearly all its photons and the ratio estimator no bias: only a little more noise). Invalid texels (inside geometry) have area and flux 0: they add nothing.
uniform sampler2D flux_area;   // rgb = photon flux (W), a = texel area (m^2)
uniform isampler2D surface_id; // owner island, 0 = no surface
uniform sampler2D normals;     // rgb = unit normal
uniform sampler2D extra;       // r = sum of squared photon luminance, g = half-A luminance

const float CUT_SHARE = 0.05;

layout(location = 0) out vec4 out0;  // E rgb, chosen radius
layout(location = 1) out vec4 out1;  // half-A luminance of E, cut flag, UV radius

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    ivec2 size = textureSize(flux_area, 0);
    int id = texelFetch(surface_id, p, 0).r;
    if (id == 0) {
        out0 = vec4(0.0);
        out1 = vec4(0.0);
        return;
    }
    vec3 n = texelFetch(normals, p, 0).rgb;
    clear_bins();
    int chosen = n_max;
    float u_max = float(n_max * n_max + n_max) + 0.125;
    vec4 c0 = vec4(0.0), c1 = vec4(0.0), cm = vec4(0.0);
    for (int k = 0; k <= n_max; ++k) {
        int steps = k == 0 ? 1 : 8 * k;
        for (int i = 0; i < steps; ++i) {
            // Walk ring k: the top and bottom rows, then the columns between them.
            ivec2 d;
            if (k == 0) d = ivec2(0);
            else if (i < 2 * k + 1) d = ivec2(i - k, -k);
            else if (i < 4 * k + 2) d = ivec2(i - 3 * k - 1, k);
            else if (i < 6 * k + 1) d = ivec2(-k, i - 5 * k - 1);
            else d = ivec2(k, i - 7 * k);
            float u = float(d.x * d.x + d.y * d.y);
            if (u > u_max) continue;
            ivec2 q = p + d;
            if (any(lessThan(q, ivec2(0))) || any(greaterThanEqual(q, size)) ||
                texelFetch(surface_id, q, 0).r != id) {
                add_cut(u);
                continue;
            }
            vec4 fa = texelFetch(flux_area, q, 0);
            if (fa.a <= 0.0) continue;
            if (!normals_agree(n, texelFetch(normals, q, 0).rgb)) continue;
            add(u, fa, texelFetch(extra, q, 0));
        }
        // Bins 0..k are complete: can radius k stop here?
        c0 += F0[k]; c1 += F1[k]; cm += MM[k];
        if (k < n_min) continue;
        if (k == n_max || meets_target(k, c0, c1, cm)) {
            chosen = k;
            break;
        }
    }
    finish(chosen, out0, out1);
    bool cut = cut_share(chosen) > CUT_SHARE;
    out1.g = cut ? 1.0 : 0.0;
    out1.b = float(chosen);
}
