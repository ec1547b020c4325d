"""Small numpy meshes for the engine tests (no bpy): a cube, a latitude-longitude sphere
and an icosphere, as (vertices (V, 3), triangles (T, 3))."""
import numpy as np


def cube(size=1.0, offset=(0.0, 0.0, 0.0)):
    """8 shared vertices, 12 outward-facing triangles."""
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v * size + np.asarray(offset), f


def uv_sphere(n, radius=1.0):
    """Latitude-longitude sphere: n rings, 2n segments, poles shared."""
    th = np.linspace(0, np.pi, n + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, 2 * n + 1)[:-1]
    ring = np.stack([np.outer(np.sin(th), np.cos(ph)), np.outer(np.sin(th), np.sin(ph)),
                     np.repeat(np.cos(th)[:, None], 2 * n, axis=1)], axis=-1).reshape(-1, 3)
    v = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]]) * radius
    m = 2 * n
    j = np.arange(m)
    tris = [np.stack([np.zeros(m, int), 1 + j, 1 + (j + 1) % m], 1)]
    for i in range(n - 2):
        a = 1 + i * m + j
        b = 1 + i * m + (j + 1) % m
        tris += [np.stack([a, a + m, b + m], 1), np.stack([a, b + m, b], 1)]
    base = 1 + (n - 2) * m
    tris.append(np.stack([base + j, np.full(m, len(v) - 1), base + (j + 1) % m], 1))
    return v, np.concatenate(tris)


def icosphere(subdiv):
    """Unit icosphere with shared (watertight) vertices, faces wound outward."""
    t = (1 + 5 ** 0.5) / 2
    verts = [np.array(p, float) / np.linalg.norm(p) for p in
             [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t),
              (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
             (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
             (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    for _ in range(subdiv):
        cache = {}

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return np.array(verts), np.array(faces)
