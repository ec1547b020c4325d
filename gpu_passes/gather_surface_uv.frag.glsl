// The surface gather, pass 1: the paper's loop over the (2N+1)^2 texel neighbourhood in
// the lightmap, same surface id, similar normal. The offsets come sorted by the bin of
// the smallest radius that includes them (``offsets``, ``bin_end``), so after the
// offsets of bin k every sum for radius k is complete: the texel stops as soon as its
// radius meets the noise target, and no per-bin storage is needed (plain accumulators;
// llvmpipe runs arrays indexed at run time lane by lane).
// A texel whose chosen kernel reaches beyond its own island (an empty texel, another
// island, the image edge) for more than CUT_SHARE of its weight is flagged: pass 2
// gathers it again in world space, across the UV seam (below that share the kernel
// keeps nearly all its photons and the ratio estimator no bias, only a little more
// noise). Invalid texels (inside geometry) have area and flux 0: they add nothing.
uniform sampler2D flux_area;   // rgb = photon flux (W), a = texel area (m^2)
uniform isampler2D surface_id; // owner island, 0 = no surface
uniform sampler2D normals;     // rgb = unit normal
uniform sampler2D extra;       // r = sum of squared photon luminance, g = half-A luminance
uniform isampler2D offsets;    // (dx, dy), sorted by bin
uniform int bin_end[NMAX + 1]; // offsets[bin_end[k - 1] .. bin_end[k]) are bin k

const float CUT_SHARE = 0.05;

layout(location = 0) out vec4 out0;  // E rgb, chosen radius
layout(location = 1) out vec4 out1;  // half-A luminance of E, cut flag, world radius

// Would radius k meet share x the target with its whole disc? The noise variance scales
// as 1 / (the share of the kernel it keeps).
bool whole_disc_meets(int k, float share, vec4 c0, vec4 c1, vec4 cm, vec4 ck, float ref) {
    float r2 = (float(k) + 0.5) * (float(k) + 0.5);
    float lost = ck.x - ck.y / r2, kept = ck.z - ck.w / r2;
    float level = dot(c0.rgb - c1.rgb / r2, LUMA);
    float scale = max(level, ref * (c0.a - c1.a / r2));
    float var = cm.x - 2.0 * cm.y / r2 + cm.z / (r2 * r2);
    return level > 0.0 && kept > 0.0 &&
        var * kept / (kept + max(lost, 0.0)) <= share * target2 * scale * scale;
}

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
    float ref = texelFetch(ref_level, p, 0).r;
    // Sums over bins 0..k: (flux, area), u (flux, area), (m, u m, u^2 m, half-A lum),
    // u half-A lum, and texel counts (cut, u cut, kept, u kept).
    vec4 c0 = vec4(0.0), c1 = vec4(0.0), cm = vec4(0.0), ck = vec4(0.0);
    float cl = 0.0;
    int chosen = n_max;
    int world = -1;
    int fine = -1;  // the first radius whose whole disc would reach the growth's noise
    int met = -1;
    bool biased = false;
    vec2 iv = vec2(-1e30, 1e30);
    // The sums of the radius chosen (a step past it when Lepski's rule stops there).
    vec4 p0 = vec4(0.0), p1 = vec4(0.0), pm = vec4(0.0), pk = vec4(0.0);
    float pl = 0.0;
    int e = 0;
    for (int k = 0; k <= n_max; ++k) {
        p0 = c0; p1 = c1; pm = cm; pk = ck; pl = cl;
        for (; e < bin_end[k]; ++e) {
            ivec2 d = texelFetch(offsets, ivec2(e, 0), 0).rg;
            float u = float(d.x * d.x + d.y * d.y);
            ivec2 q = p + d;
            if (any(lessThan(q, ivec2(0))) || any(greaterThanEqual(q, size)) ||
                texelFetch(surface_id, q, 0).r != id) {
                ck.xy += vec2(1.0, u);
                continue;
            }
            vec4 fa = texelFetch(flux_area, q, 0);
            if (fa.a <= 0.0) continue;
            if (!normals_agree(n, texelFetch(normals, q, 0).rgb)) continue;
            vec4 ex = texelFetch(extra, q, 0);
            c0 += fa;
            c1 += u * fa;
            cm += vec4(ex.x, u * ex.x, u * u * ex.x, ex.y);
            cl += u * ex.y;
            ck.zw += vec2(1.0, u);
        }
        if (k < n_min) continue;
        // The first radii whose whole disc would meet the target, and the growth's
        // noise (ICI_FINE2 of it): the world pass's bound.
        if (world < 0 && whole_disc_meets(k, 1.0, c0, c1, cm, ck, ref)) world = k;
        if (world >= 0 && fine < 0 && whole_disc_meets(k, ICI_FINE2, c0, c1, cm, ck, ref))
            fine = k;
        if (choose_step(k, n_max, c0, c1, cm, ref, iv, met, biased, chosen)) {
            if (chosen < k) {
                c0 = p0; c1 = p1; cm = pm; ck = pk; cl = pl;
            }
            break;
        }
    }
    // The world pass's largest radius: the bound of the radius the whole disc would
    // need (a texel on a small island needs a wide radius in the lightmap, but not
    // across the seam, where the world pass finds the photons its island lacks): one
    // more than it without Lepski's rule; with it, one more than the radius whose whole
    // disc would reach the growth's noise (ICI_FINE2).
    if (ici_kappa > 0.0) world = fine >= 0 ? min(n_max, fine + 1) : chosen;
    else world = world < 0 ? chosen : min(chosen, world + 1);
    float r2 = (float(chosen) + 0.5) * (float(chosen) + 0.5);
    vec4 s = c0 - c1 / r2;
    float la = cm.w - cl / r2;
    float lost = ck.x - ck.y / r2;
    float kept = ck.z - ck.w / r2;
    bool cut = lost > 0.0 && lost / (lost + kept) > CUT_SHARE;
    if (s.a > 0.0) {
        out0 = vec4(s.rgb / s.a, float(chosen));
        out1 = vec4(la / s.a, cut ? 1.0 : 0.0, float(world), 0.0);
    } else {
        out0 = vec4(0.0, 0.0, 0.0, float(chosen));
        out1 = vec4(0.0, cut ? 1.0 : 0.0, float(world), 0.0);
    }
}
