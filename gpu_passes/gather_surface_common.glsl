// Shared by the two passes of the surface gather (gather_surface_uv / _world): the
// radius choice. Included after the #version line.
//
// Epanechnikov weights are linear in u = d^2 / t^2 (d the distance, t the texel size):
// w = 1 - u / (N + 1/2)^2 for the texels with u <= N^2 + N + 1/8 (the 1/8 keeps a world
// distance that rounds a hair past N^2 + N, a texel exactly on the rim, inside; for the
// integer u of the lightmap loop it changes nothing). So every sum the estimator needs,
// for any radius N, follows from a few moments of the neighbours it includes:
//   sum w Phi = S0 - S1 / R^2,  sum w^2 m = M0 - 2 M1 / R^2 + M2 / R^4,  R = N + 1/2,
// summed over the neighbours with u <= N^2 + N + 1/8. The radius is chosen per texel,
// after the sums (``choose_step``): at least the smallest N whose gathered estimate has
// relative noise <= target (from the photons' second moments m, a compound-Poisson
// variance), so dark texels gather wider and bright ones sharper; then wider still while
// the estimates of all the radii so far agree (Lepski's rule, the intersection of
// confidence intervals E_n +- kappa sigma_n stays non-empty): where the light is even
// the kernel keeps growing and the error keeps falling with photons, where it bends the
// disagreement of a wider disc stops it before its bias shows. Growth stops where the
// noise is a quarter of the target (ICI_FINE2), or at n_max.
#define NMAX 16

uniform int n_min;          // the smallest radius chosen (fixed kernel: n_min = n_max)
uniform int n_max;          // the largest radius (<= NMAX)
uniform float target2;      // target relative noise, squared
uniform float ici_kappa;    // Lepski's interval half-width in sigmas; 0 = stop at target
uniform float normal_threshold;
uniform bool strict_normals;
uniform sampler2D ref_level; // r = surface_gather.reference_level (W/m^2, luminance)

// const vec3 LUMA: prepended by surface_gather._source from lights.LUMINANCE.

bool normals_agree(vec3 n, vec3 m) {
    // Identical normals always pass (the rounding of dot(n, n) must not reject a
    // texel's own normal); otherwise the cosine test.
    if (all(equal(m, n))) return true;
    return !strict_normals && dot(n, m) >= normal_threshold;
}


// Radii whose relative noise is above this do not enter the intersection: their sigma,
// read from a handful of photons, is itself too uncertain.
const float ICI_RELIABLE2 = 0.09;

// Growth stops once the noise is this share of the target (squared): the photons then
// say all they can at this radius; the error falls with photons down to it.
const float ICI_FINE2 = 0.0625;

// One step of the radius choice at radius n, given the sums c0, c1, cm of bins 0..n
// (call for n = n_min .. n_last in order) and the texel's reference level ref. iv is the running intersection of the
// confidence intervals, met the first radius meeting the target (-1: none yet), biased
// whether the intervals disagreed before that. True when the choice is made: chosen.
bool choose_step(int n, int n_last, vec4 c0, vec4 c1, vec4 cm, float ref, inout vec2 iv,
                 inout int met, inout bool biased, out int chosen) {
    float r2 = (float(n) + 0.5) * (float(n) + 0.5);
    float level = dot(c0.rgb - c1.rgb / r2, LUMA);
    float area = c0.a - c1.a / r2;
    float var = max(cm.x - 2.0 * cm.y / r2 + cm.z / (r2 * r2), 0.0);
    chosen = n;
    if (ici_kappa > 0.0 && !biased && level > 0.0 && area > 0.0 &&
        var <= ICI_RELIABLE2 * level * level) {
        float e = level / area, h = ici_kappa * sqrt(var) / area;
        vec2 next = vec2(max(iv.x, e - h), min(iv.y, e + h));
        if (next.x > next.y) {
            if (met >= 0) {
                chosen = n - 1;  // the widest radius that agreed
                return true;
            }
            biased = true;
        } else {
            iv = next;
        }
    }
    // Below the reference level the target is absolute (reference_level).
    float scale = max(level, ref * area);
    if (met < 0 && level > 0.0 && var <= target2 * scale * scale) met = n;
    if (n == n_last) return true;
    return met >= 0 && (biased || ici_kappa <= 0.0 ||
                        var <= ICI_FINE2 * target2 * scale * scale);
}
