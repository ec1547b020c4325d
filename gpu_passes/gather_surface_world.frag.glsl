// The surface gather, pass 2: texels whose UV kernel was cut by their island's border
// gather again over the texels within the same world distance, whatever island they lie
// in (a spatial hash of the texels' world positions): the gather is not cut by UV
// seams. The id test becomes a test of the surface itself: the same object, a similar
// normal and a neighbour close to the texel's tangent plane. Radius: chosen as in pass
// 1, at most pass 1's radius (the neighbours across the seam only add photons).
uniform sampler2D flux_area;
uniform isampler2D surface_id;
uniform sampler2D normals;
uniform sampler2D extra;       // b = texel world size t (m), a = object
uniform sampler2D positions;   // rgb = world position less `origin`
uniform sampler2D pass1;       // pass 1's out1: g = cut flag, b = its radius
uniform isampler2D cells;      // per hash bucket: r = first entry, g = entry count
// The texels with area, sorted by bucket, each one's data in the same row of five
// textures: a bucket's neighbours are read in order, not scattered over the map.
uniform isampler2D ent_cell;   // rgb = cell
uniform sampler2D ent_fa;      // flux rgb, area
uniform sampler2D ent_pos;     // rgb = position less `origin`, a = object
uniform sampler2D ent_normal;  // rgb = normal
uniform sampler2D ent_extra;   // r = squared-luminance sum, g = half-A luminance
uniform vec3 origin;           // grid origin, same frame as positions
uniform float cell_size;
// Power-of-two sizes: bit masks and shifts, since llvmpipe runs integer division one
// SIMD lane at a time.
uniform int table_mask;        // hash table size - 1
uniform int table_shift;       // log2 of the cells texture's width
uniform int entries_shift;     // log2 of the entry textures' width
uniform float plane_tolerance; // of the kernel radius

layout(location = 0) out vec4 out0;
layout(location = 1) out vec4 out1;

int bucket(ivec3 c) {
    uint h = (uint(c.x) * 73856093u) ^ (uint(c.y) * 19349663u) ^ (uint(c.z) * 83492791u);
    return int(h & uint(table_mask));
}

ivec2 at(int index, int shift) {
    return ivec2(index & ((1 << shift) - 1), index >> shift);
}

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    vec4 first = texelFetch(pass1, p, 0);
    if (first.g < 0.5 || texelFetch(surface_id, p, 0).r == 0) discard;
    int n_cap = int(first.b + 0.5);
    vec3 n = texelFetch(normals, p, 0).rgb;
    vec3 x = texelFetch(positions, p, 0).rgb;
    vec4 mine = texelFetch(extra, p, 0);
    float t = mine.b;
    float u_max = float(n_cap * n_cap + n_cap) + 0.125;
    float reach = sqrt(u_max) * t;
    float plane = plane_tolerance * (float(n_cap) + 0.5) * t;
    clear_bins();
    ivec3 c_lo = ivec3(floor((x - reach - origin) / cell_size));
    ivec3 c_hi = ivec3(floor((x + reach - origin) / cell_size));
    for (int cz = c_lo.z; cz <= c_hi.z; ++cz)
    for (int cy = c_lo.y; cy <= c_hi.y; ++cy)
    for (int cx = c_lo.x; cx <= c_hi.x; ++cx) {
        ivec3 c = ivec3(cx, cy, cz);
        // Cells that the kernel's sphere does not touch.
        vec3 lo = origin + vec3(c) * cell_size;
        vec3 nearest = clamp(x, lo, lo + cell_size);
        if (dot(nearest - x, nearest - x) > reach * reach) continue;
        ivec2 range = texelFetch(cells, at(bucket(c), table_shift), 0).rg;
        for (int e = range.r; e < range.r + range.g; ++e) {
            ivec2 q = at(e, entries_shift);
            if (texelFetch(ent_cell, q, 0).rgb != c) continue;  // another cell, same bucket
            vec4 pos = texelFetch(ent_pos, q, 0);
            if (pos.a != mine.a) continue;  // seams lie within one object
            vec3 dx = pos.rgb - x;
            float u = dot(dx, dx) / (t * t);
            if (u > u_max) continue;
            if (abs(dot(dx, n)) > plane) continue;
            if (!normals_agree(n, texelFetch(ent_normal, q, 0).rgb)) continue;
            add(u, texelFetch(ent_fa, q, 0), texelFetch(ent_extra, q, 0));
        }
    }
    finish(n_cap, out0, out1);
    out1.g = 1.0;
    out1.b = float(n_cap);
}
