#version 330
// Texel maps, pass 2 (after the id pass): the texel's owner, the surface id that covers
// most of its S x S supersamples (ties: the larger id). A texel that two UV islands share
// (islands that touch, zero margins, overlaps) belongs to one island only; pass 3 then
// sums area, normal and position of the owner's samples alone, and the tracer bins only
// the owner's photons there, so flux and area of a texel always speak of one surface.
uniform sampler2D u_id;
uniform int u_s;

out float out_owner;

void main() {
    ivec2 base = ivec2(gl_FragCoord.xy) * u_s;
    float best = 0.0;
    int best_count = 0;
    for (int k = 0; k < u_s * u_s; ++k) {
        float id = texelFetch(u_id, base + ivec2(k % u_s, k / u_s), 0).r;
        if (id <= 0.0) continue;
        int count = 0;
        for (int j = 0; j < u_s * u_s; ++j) {
            count += int(texelFetch(u_id, base + ivec2(j % u_s, j / u_s), 0).r == id);
        }
        if (count > best_count || (count == best_count && id > best)) {
            best = id;
            best_count = count;
        }
    }
    out_owner = best;
}
