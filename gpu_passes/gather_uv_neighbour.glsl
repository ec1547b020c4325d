// The surface gather's UV neighbourhood, shared by gather_view and gather_directional
// (included by gather._program; the including shader declares surface_id, geometry
// (rgb = unit normal), normal_threshold and strict_normals): the Epanechnikov weight
// 1 - u / (N + 1/2)^2 of the neighbour p + d of texel p (surface id, normal n, radius N),
// or -1 where it is not gathered: beyond N + 1/2 (u > N^2 + N + 1/8), outside the image,
// on another surface, or with a normal further than normal_threshold (any other normal
// with strict_normals).
float uv_neighbour_weight(ivec2 p, ivec2 d, int id, vec3 n, int radius) {
    float u = float(d.x * d.x + d.y * d.y);
    ivec2 q = p + d;
    if (u > float(radius * radius + radius) + 0.125 || any(lessThan(q, ivec2(0)))
            || any(greaterThanEqual(q, textureSize(surface_id, 0))))
        return -1.0;
    if (texelFetch(surface_id, q, 0).r != id) return -1.0;
    vec3 nq = texelFetch(geometry, q, 0).rgb;
    if (!all(equal(nq, n)) && (strict_normals || dot(n, nq) < normal_threshold)) return -1.0;
    float r2 = (float(radius) + 0.5) * (float(radius) + 0.5);
    return 1.0 - u / r2;
}
