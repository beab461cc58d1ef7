"""Surface geometry of the tissue: smooth (vertex-interpolated) normals and the target mask.

pybullet's ray hits carry the flat normal of the triangle they hit; the planner and the safety
checks want the smooth normal a surgeon would see, so it is interpolated here from the mesh's
vertex normals at the hit point (closest triangle, barycentric weights).
"""

from __future__ import annotations

import numpy as np


class SurfaceModel:
    """The tissue mesh (world coordinates) with smooth-normal queries."""

    def __init__(self, mesh):
        from scipy.spatial import cKDTree

        # Texture seams split vertices in an OBJ; merged by position, the vertex normals are
        # shared across a seam and stay smooth there.
        self.mesh = mesh.copy()
        self.mesh.merge_vertices(merge_tex=True, merge_norm=True)
        self._vertex_normals = np.asarray(self.mesh.vertex_normals)
        # Plain arrays and a KD-tree over triangle centroids: the closed loop asks for a few
        # normals every tick, and trimesh's exact nearest-point query costs milliseconds each
        # (rebuilding and hashing its caches); a candidate search over the 8 nearest
        # triangles gives the same triangle for points on the surface in about 0.1 ms.
        self._faces = np.asarray(self.mesh.faces)
        self._tri = np.asarray(self.mesh.triangles)
        self._face_normals = np.asarray(self.mesh.face_normals)
        self._tree = cKDTree(self._tri.mean(axis=1))

    def smooth_normals(self, points: np.ndarray) -> np.ndarray:
        """Return unit normals [N, 3] at points [N, 3] on (or very near) the surface.

        Barycentric interpolation of the vertex normals over the triangle under each point;
        the orientation is the mesh's (for the built-in patches: +z side, away from the organ).
        Points farther than 1 mm from every candidate triangle fall back on trimesh's exact
        closest-point query.
        """
        points = np.asarray(points, np.float64).reshape(-1, 3)
        if len(points) == 0:
            return np.zeros((0, 3))
        k = min(8, len(self._tri))
        _, idx = self._tree.query(points, k=k)
        idx = np.asarray(idx).reshape(len(points), k)
        tri, bary, off = self._candidates(points, idx)
        bad = off > 1e-3
        if np.any(bad):
            import trimesh

            closest, _, t = self.mesh.nearest.on_surface(points[bad])
            tri[bad] = t
            bary[bad] = trimesh.triangles.points_to_barycentric(self._tri[t], closest)
        bary = np.clip(bary, 0.0, 1.0)
        n = np.einsum("nk,nkd->nd", bary, self._vertex_normals[self._faces[tri]])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        # Degenerate interpolation (opposite vertex normals): fall back on the face normal.
        return np.where(norm > 1e-9, n / np.maximum(norm, 1e-12), self._face_normals[tri])

    def _candidates(self, points: np.ndarray, idx: np.ndarray):
        """Return the best triangle among the candidates idx [N, k].

        Returns (triangle [N], barycentric [N, 3], distance off it [N] in m: to its plane plus how
        far outside its edges).
        """
        a, b, c = self._tri[idx, 0], self._tri[idx, 1], self._tri[idx, 2]
        v0, v1, v2 = b - a, c - a, points[:, None, :] - a
        d00, d01, d11 = (v0 * v0).sum(-1), (v0 * v1).sum(-1), (v1 * v1).sum(-1)
        d20, d21 = (v2 * v0).sum(-1), (v2 * v1).sum(-1)
        den = np.where(np.abs(d00 * d11 - d01 * d01) > 1e-30, d00 * d11 - d01 * d01, 1e-30)
        v = (d11 * d20 - d01 * d21) / den
        w = (d00 * d21 - d01 * d20) / den
        bary = np.stack([1.0 - v - w, v, w], axis=-1)
        nrm = np.cross(v0, v1)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-30)
        edge = np.sqrt(np.maximum(d00, d11))  # outside-ness in barycentric units -> metres
        off = np.abs((v2 * nrm).sum(-1)) + np.clip(-bary, 0, None).sum(-1) * edge
        best = np.argmin(off, axis=1)
        r = np.arange(len(points))
        return idx[r, best].copy(), bary[r, best], off[r, best]


def polygon_mask(points_world: np.ndarray, valid: np.ndarray, polygon_xy) -> np.ndarray:
    """Target-area mask: 1 where a pixel's surface point lies inside the target polygon.

    The polygon is defined in the tissue's 2-D parameterisation, which for every scene here is
    world x-y (the patch lies roughly in the x-y plane, z up): a surface point (x, y, z) is in
    the target area when (x, y) is inside the polygon. points_world: back-projected pixels
    [H, W, 3] [m]; valid: [H, W] bool, pixels that see the tissue; polygon_xy: a shapely
    Polygon or an [M, 2] array of vertices [m]. Returns uint8 [H, W] in {0, 1}.
    """
    import shapely

    poly = (
        polygon_xy
        if isinstance(polygon_xy, shapely.Geometry)
        else shapely.Polygon(np.asarray(polygon_xy, np.float64))
    )
    pts = np.asarray(points_world)
    x, y = pts[..., 0], pts[..., 1]
    x0, y0, x1, y1 = poly.bounds
    with np.errstate(invalid="ignore"):  # NaN (no return) compares False
        ok = np.asarray(valid, bool) & (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    inside = np.zeros(ok.shape, bool)
    # The bounding-box test is cheap; the exact test runs only on the few pixels it keeps.
    inside[ok] = shapely.contains_xy(poly, x[ok], y[ok])
    return inside.astype(np.uint8)


def tip_pose_over_surface(
    point: np.ndarray,
    normal: np.ndarray,
    standoff_m: float = 0.03,
    x_hint: np.ndarray = (-1.0, 0.0, 0.0),
) -> np.ndarray:
    """Return the probe tip pose perpendicular to the surface at `point`.

    The tip is standoff_m along the normal from point, with the probe axis (tip z) along the
    inward normal; tip x is x_hint made perpendicular to the axis (so neighbouring poses do not
    spin about the axis). Vectorised: [..., 3] -> [..., 7].

    The default x_hint matches HOME_Q, where the tip's x axis points along world -x.
    """
    from gammapilot.contract.pose import matrix_to_pose

    point = np.asarray(point, np.float64)
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    z = -n
    hint = np.broadcast_to(np.asarray(x_hint, np.float64), z.shape)
    x = hint - np.sum(hint * z, axis=-1, keepdims=True) * z
    bad = np.linalg.norm(x, axis=-1) < 1e-6
    if np.any(bad):  # hint along the axis: any perpendicular will do
        alt = np.broadcast_to(np.array([0.0, 1.0, 0.0]), z.shape)
        x = np.where(bad[..., None], alt - np.sum(alt * z, axis=-1, keepdims=True) * z, x)
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    T = np.zeros((*z.shape[:-1], 4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2] = x, y, z
    T[..., :3, 3] = point + standoff_m * n
    T[..., 3, 3] = 1.0
    return matrix_to_pose(T)


def random_probe_poses(
    mesh,
    n: int,
    seed: int,
    standoff_m: tuple[float, float] = (0.01, 0.05),
    tilt_deg: float = 15.0,
    margin_m: float = 0.0,
) -> np.ndarray:
    """Draw n tip poses [n, 7] over random points of the mesh (uniform by area).

    The probe axis lies along the inward smooth normal tilted by up to tilt_deg, the tip
    standoff_m (uniform in the range) from the surface, any rotation about the axis. margin_m
    drops points that close to the x-y border. The IK tests and benchmarks draw their
    "reachable targets over the tissue" here.
    """
    from scipy.spatial.transform import Rotation

    from gammapilot.contract.pose import matrix_to_pose, pose_to_matrix

    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(mesh.bounds)[:, :2] + [[margin_m, margin_m], [-margin_m, -margin_m]]
    pts = np.zeros((0, 3))
    draw = 0
    while len(pts) < n:
        cand, _ = mesh.sample(2 * n, return_index=True, seed=seed + 7919 * draw)
        draw += 1
        keep = np.all((cand[:, :2] >= lo) & (cand[:, :2] <= hi), axis=1)
        pts = np.concatenate([pts, cand[keep]])[:n]
    normals = SurfaceModel(mesh).smooth_normals(pts)
    T = pose_to_matrix(tip_pose_over_surface(pts, normals, 0.0))
    axis = rng.normal(size=(n, 2))
    axis = np.column_stack([axis / np.linalg.norm(axis, axis=1, keepdims=True), np.zeros(n)])
    tilt = Rotation.from_rotvec(axis * np.radians(tilt_deg) * rng.uniform(0, 1, (n, 1)))
    spin = Rotation.from_euler("z", rng.uniform(-np.pi, np.pi, (n, 1)))
    T[:, :3, :3] = T[:, :3, :3] @ (tilt * spin).as_matrix()
    T[:, :3, 3] = pts - T[:, :3, 2] * rng.uniform(*standoff_m, (n, 1))
    return matrix_to_pose(T)
