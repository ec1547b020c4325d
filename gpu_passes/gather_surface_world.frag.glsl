// The surface gather, pass 2: texels whose UV kernel was cut by their island's border
// gather again over the texels within the same world distance, whatever island they lie
// in (a spatial hash of the texels' world positions): the gather is not cut by UV
// seams. The id test becomes a test of the surface itself: a similar normal and a
// neighbour close to the texel's tangent plane. Radius: chosen as in pass 1, at most
// pass 1's radius (the neighbours across the seam only add photons).
uniform sampler2D flux_area;
uniform isampler2D surface_id;
uniform sampler2D normals;
uniform sampler2D extra;       // b = texel world size t (m)
uniform sampler2D positions;   // rgb = world position less `origin`
uniform sampler2D pass1;       // pass 1's out1: g = cut flag, b = its radius
uniform isampler2D cells;      // per hash bucket: r = first entry, g = entry count
uniform isampler2D entries;    // sorted by cell: r = texel index y W + x, gba = cell
uniform vec3 origin;           // grid origin, same frame as positions
uniform float cell_size;
uniform int table_size;
uniform int table_width;
uniform int entries_width;
uniform float plane_tolerance; // of the kernel radius

layout(location = 0) out vec4 out0;
layout(location = 1) out vec4 out1;

int bucket(ivec3 c) {
    uint h = (uint(c.x) * 73856093u) ^ (uint(c.y) * 19349663u) ^ (uint(c.z) * 83492791u);
    return int(h % uint(table_size));
}

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    vec4 first = texelFetch(pass1, p, 0);
    if (first.g < 0.5 || texelFetch(surface_id, p, 0).r == 0) discard;
    ivec2 size = textureSize(flux_area, 0);
    int n_cap = int(first.b + 0.5);
    vec3 n = texelFetch(normals, p, 0).rgb;
    vec3 x = texelFetch(positions, p, 0).rgb;
    float t = texelFetch(extra, p, 0).b;
    float u_max = float(n_cap * n_cap + n_cap);
    float reach = sqrt(u_max) * t;
    float plane = plane_tolerance * (float(n_cap) + 0.5) * t;
    clear_bins();
    ivec3 c_lo = ivec3(floor((x - reach - origin) / cell_size));
    ivec3 c_hi = ivec3(floor((x + reach - origin) / cell_size));
    for (int cz = c_lo.z; cz <= c_hi.z; ++cz)
    for (int cy = c_lo.y; cy <= c_hi.y; ++cy)
    for (int cx = c_lo.x; cx <= c_hi.x; ++cx) {
        ivec3 c = ivec3(cx, cy, cz);
        int b = bucket(c);
        ivec2 range = texelFetch(cells, ivec2(b % table_width, b / table_width), 0).rg;
        for (int e = range.r; e < range.r + range.g; ++e) {
            ivec4 entry = texelFetch(entries, ivec2(e % entries_width, e / entries_width), 0);
            if (entry.yzw != c) continue;  // another cell in the same bucket
            ivec2 q = ivec2(entry.x % size.x, entry.x / size.x);
            vec4 fa = texelFetch(flux_area, q, 0);
            if (fa.a <= 0.0) continue;
            vec3 dx = texelFetch(positions, q, 0).rgb - x;
            float u = dot(dx, dx) / (t * t);
            if (u > u_max) continue;
            if (abs(dot(dx, n)) > plane) continue;
            if (!normals_agree(n, texelFetch(normals, q, 0).rgb)) continue;
            add(u, fa, texelFetch(extra, q, 0));
        }
    }
    finish(n_cap, out0, out1);
    out1.g = 1.0;
    out1.b = float(n_cap);
}
