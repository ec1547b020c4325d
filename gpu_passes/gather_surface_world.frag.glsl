// The surface gather, pass 2: texels whose UV kernel was cut by their island's border
// gather again over the texels within the same world distance, whatever island they lie
// in (a spatial hash of the texels' world positions): the gather is not cut by UV
// seams. The id test becomes a test of the surface itself: the same object, a similar
// normal and a neighbour close to the texel's tangent plane. Radius: chosen as in pass
// 1 (``choose_step``), at most pass 1's bound for it.
uniform sampler2D flux_area;
uniform isampler2D surface_id;
uniform sampler2D normals;
uniform sampler2D extra;       // b = texel world size t (m), a = object
uniform sampler2D positions;   // rgb = world position less `origin`
uniform sampler2D pass1;       // pass 1's out1: g = cut flag, b = the largest radius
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

// Bins: the candidates come in no order, so the sums of every radius are kept per bin
// (the smallest radius that includes a candidate) and the radius is chosen at the end.
vec4 F0[NMAX + 1];   // sum of (flux rgb, area)
vec4 F1[NMAX + 1];   // sum of u * (flux rgb, area)
vec4 MM[NMAX + 1];   // sum of (m, u m, u^2 m, half-A luminance)
float LA1[NMAX + 1]; // sum of u * half-A luminance

void clear_bins() {
    for (int b = 0; b <= NMAX; ++b) {
        F0[b] = vec4(0.0);
        F1[b] = vec4(0.0);
        MM[b] = vec4(0.0);
        LA1[b] = 0.0;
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
}

// Choose the radius from bins 0..n_cap (all complete) and write the estimate:
// out0 = (E rgb, N), out1 = (half-A luminance of E, 0, 0, 0). Returns N.
int finish(int n_cap, out vec4 out0, out vec4 out1) {
    vec4 c0 = vec4(0.0), c1 = vec4(0.0), cm = vec4(0.0);
    float cl = 0.0;
    int chosen = n_cap;
    int met = -1;
    bool biased = false;
    vec2 iv = vec2(-1e30, 1e30);
    vec4 p0 = c0, p1 = c1, pm = cm;  // the sums one radius back
    float pl = cl;
    for (int n = 0; n <= n_cap; ++n) {
        p0 = c0; p1 = c1; pm = cm; pl = cl;
        c0 += F0[n]; c1 += F1[n]; cm += MM[n]; cl += LA1[n];
        if (n < n_min) continue;
        if (choose_step(n, n_cap, c0, c1, cm, texelFetch(ref_level, ivec2(gl_FragCoord.xy), 0).r,
                        iv, met, biased, chosen)) {
            if (chosen < n) {
                c0 = p0; c1 = p1; cm = pm; cl = pl;
            }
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
