#version 330
// The paper's first form: each texel p loops over its (2N+1)^2 neighbours q, keeps those
// on the same surface with a similar normal, and returns
//   E(p) = sum w(q-p) Phi(q) / sum w(q-p) A(q).
uniform sampler2D flux_area;   // rgb = photon flux (W), a = texel area (m^2)
uniform isampler2D surface_id; // 0 = no surface
uniform sampler2D normals;     // rgb = unit normal
uniform sampler2D kernel;      // (2N+1)^2 weights, centre at (N, N)
uniform int radius;
uniform float normal_threshold;
uniform bool strict_normals;   // threshold >= 1: accept identical normals only

out vec4 irradiance;

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    ivec2 size = textureSize(flux_area, 0);
    int id = texelFetch(surface_id, p, 0).r;
    if (id == 0) {
        irradiance = vec4(0.0);
        return;
    }
    vec3 n = texelFetch(normals, p, 0).rgb;
    // Clamp the loop to the image instead of testing every offset: no wrap-around and
    // a kernel larger than the image costs no more than the image.
    ivec2 lo = max(p - ivec2(radius), ivec2(0));
    ivec2 hi = min(p + ivec2(radius), size - 1);
    vec4 sum = vec4(0.0);
    for (int y = lo.y; y <= hi.y; ++y) {
        for (int x = lo.x; x <= hi.x; ++x) {
            ivec2 q = ivec2(x, y);
            if (texelFetch(surface_id, q, 0).r != id) continue;
            vec3 m = texelFetch(normals, q, 0).rgb;
            // Identical normals always pass (the rounding of dot(n, n) must not reject
            // a texel's own normal); otherwise the cosine test.
            bool same = all(equal(m, n));
            if (!same && (strict_normals || dot(n, m) < normal_threshold)) continue;
            float w = texelFetch(kernel, q - p + ivec2(radius), 0).r;
            sum += w * texelFetch(flux_area, q, 0);
        }
    }
    irradiance = sum.a > 0.0 ? vec4(sum.rgb / sum.a, 1.0) : vec4(0.0);
}
