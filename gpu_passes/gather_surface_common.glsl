// Shared by the two passes of the surface gather (gather_surface_uv / _world): the
// radius choice. Included after the #version line.
//
// Epanechnikov weights are linear in u = d^2 / t^2 (d the distance, t the texel size):
// w = 1 - u / (N + 1/2)^2 for the texels with u <= N^2 + N + 1/8 (the 1/8 keeps a world
// distance that rounds a hair past N^2 + N, a texel exactly on the rim, inside; for the
// integer u of the lightmap loop it changes nothing). So every sum the estimator needs,
// for any radius N, follows from a few moments of the neighbours it includes:
//   sum w Phi = S0 - S1 / R^2,  sum w^2 m = M0 - 2 M1 / R^2 + M2 / R^4,  R = N + 1/2,
// summed over the neighbours with u <= N^2 + N + 1/8. The radius is chosen per texel, after the sums, as the
// smallest N whose gathered estimate has relative noise <= target (from the photons'
// second moments m, a compound-Poisson variance): the noise is the same everywhere, dark
// texels gather wider, bright ones sharper.
#define NMAX 16

uniform int n_min;          // the smallest radius chosen (fixed kernel: n_min = n_max)
uniform int n_max;          // the largest radius (<= NMAX)
uniform float target2;      // target relative noise, squared
uniform float normal_threshold;
uniform bool strict_normals;

// const vec3 LUMA: prepended by surface_gather._source from lights.LUMINANCE.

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
