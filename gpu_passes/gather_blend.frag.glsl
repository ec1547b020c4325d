#version 330
// The paper's second form: one pass per kernel offset d, additively blended into the
// accumulation target. Each pass adds w(d) * a(p, p+d) * (Phi(p+d), A(p+d)) to texel p;
// the division rgb / a happens after the last pass.
uniform sampler2D flux_area;   // rgb = photon flux (W), a = texel area (m^2)
uniform isampler2D surface_id; // 0 = no surface
uniform sampler2D normals;     // rgb = unit normal
uniform ivec2 offset;          // d = q - p
uniform float weight;          // kernel weight w(d), > 0
uniform float normal_threshold;
uniform bool strict_normals;   // threshold >= 1: accept identical normals only

out vec4 contribution;

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    ivec2 q = p + offset;
    ivec2 size = textureSize(flux_area, 0);
    // Outside the image (no wrap-around) or off the surface: add nothing.
    if (any(lessThan(q, ivec2(0))) || any(greaterThanEqual(q, size))) discard;
    int id = texelFetch(surface_id, p, 0).r;
    if (id == 0 || texelFetch(surface_id, q, 0).r != id) discard;
    vec3 n = texelFetch(normals, p, 0).rgb;
    vec3 m = texelFetch(normals, q, 0).rgb;
    bool same = all(equal(m, n));
    if (!same && (strict_normals || dot(n, m) < normal_threshold)) discard;
    contribution = weight * texelFetch(flux_area, q, 0);
}
