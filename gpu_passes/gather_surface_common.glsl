// Shared by the two passes of the surface gather (gather_surface_uv / _world): the
// kernel bins and the radius choice. Included after the #version line.
//
// Epanechnikov weights are linear in u = d^2 / t^2 (d the distance, t the texel size):
// w = 1 - u / (N + 1/2)^2 for the texels with u <= N^2 + N (+ 1/8, see bin_of). So every sum the estimator
// needs, for EVERY radius N at once, follows from a few moments of the neighbours kept
// per bin b (the smallest N that includes the neighbour):
//   sum w Phi = S0 - S1 / R^2,  sum w^2 m = M0 - 2 M1 / R^2 + M2 / R^4,  R = N + 1/2,
// summed over the bins 0..N. The radius is chosen per texel, after the sums, as the
// smallest N whose gathered estimate has relative noise <= target (from the photons'
// second moments m, a compound-Poisson variance): the noise is the same everywhere, dark
// texels gather wider, bright ones sharper.
#define NMAX 16

uniform int n_min;          // the smallest radius chosen (fixed kernel: n_min = n_max)
uniform int n_max;          // the largest radius (<= NMAX)
uniform float target2;      // target relative noise, squared
uniform float normal_threshold;
uniform bool strict_normals;

const vec3 LUMA = vec3(0.2126, 0.7152, 0.0722);

vec4 F0[NMAX + 1];   // sum of (flux rgb, area)
vec4 F1[NMAX + 1];   // sum of u * (flux rgb, area)
vec4 MM[NMAX + 1];   // sum of (m, u m, u^2 m, half-A luminance)
float LA1[NMAX + 1]; // sum of u * half-A luminance
vec4 CK[NMAX + 1];   // texel counts: (cut, u cut, kept, u kept), the kernel's cut share

void clear_bins() {
    for (int b = 0; b <= NMAX; ++b) {
        F0[b] = vec4(0.0);
        F1[b] = vec4(0.0);
        MM[b] = vec4(0.0);
        LA1[b] = 0.0;
        CK[b] = vec4(0.0);
    }
}

int bin_of(float u) {
    // The smallest N >= 0 with N^2 + N + 1/8 >= u: for the integer u of the lightmap
    // loop the same as N^2 + N >= u; the 1/8 keeps a world distance that rounds a hair
    // past N^2 + N (a texel exactly on the kernel's rim) in the same bin.
    return max(0, int(ceil((sqrt(1.0 + 4.0 * max(u - 0.125, 0.0)) - 1.0) * 0.5)));
}

void add(float u, vec4 flux_area, vec4 extra) {
    int b = bin_of(u);
    if (b > n_max) return;
    F0[b] += flux_area;
    F1[b] += u * flux_area;
    MM[b] += vec4(extra.x, u * extra.x, u * u * extra.x, extra.y);
    LA1[b] += u * extra.y;
    CK[b].zw += vec2(1.0, u);
}

void add_cut(float u) {
    int b = bin_of(u);
    if (b > n_max) return;
    CK[b].xy += vec2(1.0, u);
}

// The share of radius n's kernel weight that fell on texels beyond the island's border.
float cut_share(int n) {
    vec4 c = vec4(0.0);
    for (int b = 0; b <= n; ++b) c += CK[b];
    float r2 = (float(n) + 0.5) * (float(n) + 0.5);
    float lost = c.x - c.y / r2;
    float kept = c.z - c.w / r2;
    return lost > 0.0 ? lost / (lost + kept) : 0.0;
}

bool normals_agree(vec3 n, vec3 m) {
    // Identical normals always pass (the rounding of dot(n, n) must not reject a
    // texel's own normal); otherwise the cosine test.
    if (all(equal(m, n))) return true;
    return !strict_normals && dot(n, m) >= normal_threshold;
}

// Does radius n meet the noise target, given the sums c0, c1, cm of bins 0..n?
bool meets_target(int n, vec4 c0, vec4 c1, vec4 cm) {
    float r2 = (float(n) + 0.5) * (float(n) + 0.5);
    float level = dot(c0.rgb - c1.rgb / r2, LUMA);
    float var = cm.x - 2.0 * cm.y / r2 + cm.z / (r2 * r2);
    return level > 0.0 && var <= target2 * level * level;
}

// Choose the radius from bins 0..n_cap (all complete) and write the estimate:
// out0 = (E rgb, N), out1 = (half-A luminance of E, 0, 0, 0). Returns N.
int finish(int n_cap, out vec4 out0, out vec4 out1) {
    vec4 c0 = vec4(0.0), c1 = vec4(0.0), cm = vec4(0.0);
    float cl = 0.0;
    int chosen = n_cap;
    for (int n = 0; n <= n_cap; ++n) {
        c0 += F0[n]; c1 += F1[n]; cm += MM[n]; cl += LA1[n];
        if (n < n_min) continue;
        if (n == n_cap || meets_target(n, c0, c1, cm)) {
            chosen = n;
            break;
        }
    }
    float r2 = (float(chosen) + 0.5) * (float(chosen) + 0.5);
    vec4 s = c0 - c1 / r2;
    float la = cm.w - cl / r2;
    if (s.a > 0.0) {
        out0 = vec4(s.rgb / s.a, float(chosen));
        out1 = vec4(la / s.a, 0.0, 0.0, 0.0);
    } else {
        out0 = vec4(0.0, 0.0, 0.0, float(chosen));
        out1 = vec4(0.0);
    }
    return chosen;
}
