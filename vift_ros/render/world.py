"""A procedural, static street world along a KITTI ground-truth path (numpy; no GL here).

The road follows the driven path 1.65 m below the camera (KITTI's camera height), resampled by arc length and
extended straight beyond both ends. Kerbs, sidewalks and terrain run beside it; buildings, trees, poles and parked
cars stand beyond the kerb. Nothing stands within ``road half width + MARGIN`` of any path point of the whole
sequence, so loops and crossings stay open. Everything random comes from ``numpy.random.default_rng(seed)``: the
seed changes the world (layout, colours, textures, sun, exposure), never the path.

Geometry is unindexed triangles of :data:`FLOATS` float32 per vertex (position, normal, colour + parameter,
material + two surface coordinates + object id), sorted into chunks along the path for distance culling.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from scipy.ndimage import gaussian_filter, gaussian_filter1d
from scipy.spatial import cKDTree

from vift_ros.data.kitti import KITTI_CAMERA_HEIGHT

STEP = 1.0             # m, path resampling (upper bound)
EXTEND = 200.0         # m of straight road before the first and after the last pose
KERB = 0.15            # m, sidewalk height above the road
SINK = 4.0             # m: buildings and trunks reach this far below the ground (terrain may be lowered)
MARGIN = 0.3           # m, objects keep road half width + MARGIN from every path point
CHUNK = 40.0           # m of path per culling chunk
TERRAIN_EDGES = np.array([0.0, 3.0, 8.0, 16.0, 30.0, 55.0, 90.0])  # m beyond the sidewalk
RIBBON_STEP = 2.0      # m between rows of road, kerb and sidewalk quads
TERRAIN_STEP = 6.0     # m between rows of terrain quads
CEILING_RADIUS = 60.0  # m: roads that bound the terrain height (_Street._terrain_ceiling)
CEILING_SLOPE = 0.1    # terrain rises at most this much per metre away from any road
CONFLICT_HEIGHT = 0.5  # m: overlapping passes further apart in height hide each other's ground (hidden_ribbons)
WINDOW = (-40.0, 120.0)  # m of path around a pose (arc length) whose ground is always drawn
PASS_LIFT = 0.02       # m, road lift per earlier pass over the same place (no z-fighting on loops)
FLOATS = 14            # pos 3, normal 3, colour 4 (rgb + parameter), attr 4 (material, a, b, id)
TEXTURE_SIZE = 512


class Material(IntEnum):
    """Shader material ids (``attr[0]``); the fragment shader of :mod:`vift_ros.render.gl` switches on them."""

    ROAD = 0
    KERB = 1
    SIDEWALK = 2
    TERRAIN = 3
    FACADE = 4
    ROOF = 5
    PLAIN = 6
    TRUNK = 7
    CROWN = 8
    CAR = 9
    GLASS = 10
    MARKER = 11


@dataclass(frozen=True)
class Style:
    """Seed-dependent look: shader uniforms (colours are display-space RGB in 0..1) and the noise texture."""

    uniforms: dict[str, tuple[float, ...] | float]
    noise: np.ndarray  # (TEXTURE_SIZE, TEXTURE_SIZE, 4) uint8, tileable


@dataclass(frozen=True)
class RoadPath:
    """The road centre line: arc length ``s`` (M,), points, unit tangent / right / up (M, 3), in world metres;
    ``frame_s`` (N,) the arc length of each pose."""

    s: np.ndarray
    points: np.ndarray
    tangent: np.ndarray
    right: np.ndarray
    up: np.ndarray
    frame_s: np.ndarray


@dataclass
class World:
    """Triangles sorted by chunk and material: ``vertices`` (V, FLOATS) float32 in metres relative to ``origin``
    (world frame); ``ranges`` (K, len(Material), 2) = (first vertex, count) per chunk and material; ``spheres``
    (K, 4) = chunk bounding spheres (centre relative to origin, radius); ``up`` / ``e1`` / ``e2`` the vertical and
    two horizontal unit axes; ``half_width`` the road's; ``chunk_ids`` (K,) the chunks' numbers along the path;
    ``hidden`` (N, K) per pose, the chunks whose ground is not drawn (``_Street.hidden_ribbons``), or None."""

    vertices: np.ndarray
    ranges: np.ndarray
    spheres: np.ndarray
    origin: np.ndarray
    up: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    style: Style
    half_width: float
    chunk_ids: np.ndarray
    hidden: np.ndarray | None = None


@dataclass
class MeshBuilder:
    """Collects triangle blocks with their chunk ids; :meth:`build` sorts them into a :class:`World`."""

    blocks: list[np.ndarray] = field(default_factory=list)
    chunk_ids: list[np.ndarray] = field(default_factory=list)  # one per triangle

    def add(self, pos: np.ndarray, nrm: np.ndarray, col: np.ndarray, attr: np.ndarray, chunk: np.ndarray) -> None:
        """Triangles (T, 3, ...) given as pos/nrm (T, 3, 3), col/attr (T, 3, 4) (broadcast), chunk (T,)."""
        tris = pos.shape[0]
        if tris == 0:
            return
        block = np.empty((tris, 3, FLOATS), np.float64)
        block[..., 0:3] = pos
        block[..., 3:6] = nrm
        block[..., 6:10] = col
        block[..., 10:14] = attr
        self.blocks.append(block.reshape(-1, FLOATS))
        self.chunk_ids.append(np.broadcast_to(np.asarray(chunk, np.int64), (tris,)))

    def box(self, base: np.ndarray, ax: np.ndarray, ay: np.ndarray, up: np.ndarray, size: tuple[float, float, float],
            material: Material, colour: tuple[float, ...], oid: float, chunk: int, *, roof: Material | None = None,
            b0: float = 0.0) -> None:
        """A box standing on ``base`` (centre of its bottom face): ``size`` = (length along ``ax``, width along
        ``ay``, height). Sides get surface coordinates (metres along the face, ``b0`` + metres up), the top
        ``roof`` (default ``material``); the bottom face is left out."""
        length, width, height = size
        hx, hy = ax * length / 2, ay * width / 2
        corners = [base - hx - hy, base + hx - hy, base + hx + hy, base - hx + hy]
        top = [c + up * height for c in corners]
        normals = [-ay, ax, ay, -ax]
        widths = [length, width, length, width]
        pos, nrm, attr = [], [], []
        for k in range(4):
            a, b = corners[k], corners[(k + 1) % 4]
            quad = np.array([a, b, top[(k + 1) % 4], top[k]])
            uv = np.array([[0, b0], [widths[k], b0], [widths[k], b0 + height], [0, b0 + height]])
            pos.append(quad[[0, 1, 2, 0, 2, 3]])
            nrm.append(np.broadcast_to(normals[k], (6, 3)))
            attr.append(np.column_stack([np.full(6, material), uv[[0, 1, 2, 0, 2, 3]], np.full(6, oid)]))
        pos.append(np.array(top)[[0, 1, 2, 0, 2, 3]])
        nrm.append(np.broadcast_to(up, (6, 3)))
        cap = np.array([[0, 0], [length, 0], [length, width], [0, width]])[[0, 1, 2, 0, 2, 3]]
        attr.append(np.column_stack([np.full(6, material if roof is None else roof), cap, np.full(6, oid)]))
        self.add(np.concatenate(pos).reshape(-1, 3, 3), np.concatenate(nrm).reshape(-1, 3, 3),
                 np.asarray(colour, float), np.concatenate(attr).reshape(-1, 3, 4), np.full(10, chunk))

    def build(self, origin: np.ndarray, up: np.ndarray, e1: np.ndarray, e2: np.ndarray, style: Style,
              half_width: float) -> World:
        """Sort by chunk and material, shift by ``origin``, compute the ranges and chunk bounding spheres."""
        if not self.blocks:
            raise ValueError('the world has no geometry')
        verts = np.concatenate(self.blocks)
        chunk = np.repeat(np.concatenate(self.chunk_ids), 3)
        chunks, chunk = np.unique(chunk, return_inverse=True)
        key = chunk * len(Material) + verts[:, 10].astype(np.int64)
        order = np.argsort(key, kind='stable')
        verts, key = verts[order], key[order]
        verts[:, 0:3] -= origin
        counts = np.bincount(key, minlength=len(chunks) * len(Material)).reshape(len(chunks), len(Material))
        first = (np.cumsum(counts.ravel()) - counts.ravel()).reshape(counts.shape)
        spheres = np.empty((len(chunks), 4))
        for k in range(len(chunks)):
            pts = verts[first[k, 0]:first[k, 0] + counts[k].sum(), 0:3]
            centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
            spheres[k] = (*centre, np.sqrt(((pts - centre) ** 2).sum(axis=1).max()))
        return World(verts.astype(np.float32), np.stack([first, counts], axis=-1), spheres, origin, up, e1, e2,
                     style, half_width, chunks)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def road_path(poses: np.ndarray, step: float = STEP, extend: float = EXTEND) -> RoadPath:
    """Road centre line of camera-0 poses (N, 4, 4): camera centre + 1.65 m along the camera's down axis, resampled
    by arc length (standstill frames add nothing), lightly smoothed, extended ``extend`` m straight at both ends."""
    centres = poses[:, :3, 3] + KITTI_CAMERA_HEIGHT * poses[:, :3, 1]
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    frame_s = np.concatenate([[0.0], np.cumsum(np.where(steps > 1e-6, steps, 0.0))])
    moved = np.concatenate([[True], steps > 1e-6])
    centres, down, arc = centres[moved], poses[moved, :3, 1], frame_s[moved]
    length = arc[-1]
    if length < step:  # (almost) no motion: a straight road along the first camera's forward axis
        forward = poses[0, :3, 2] - (poses[0, :3, 2] @ poses[0, :3, 1]) * poses[0, :3, 1]
        pts, dn, s = centres[:1], down[:1], np.zeros(1)
        tangent = _unit(forward)[None]
    else:
        s = np.linspace(0.0, length, int(np.ceil(length / step)) + 1)
        pts = np.column_stack([np.interp(s, arc, centres[:, k]) for k in range(3)])
        dn = np.column_stack([np.interp(s, arc, down[:, k]) for k in range(3)])
        spacing = s[1]
        pts = gaussian_filter1d(pts, 1.5 / spacing, axis=0, mode='nearest')
        dn = gaussian_filter1d(dn, 5.0 / spacing, axis=0, mode='nearest')
        tangent = _unit(np.gradient(pts, s, axis=0))
    count = int(round(extend / step))
    ramp = np.arange(1, count + 1) * step
    before = pts[0] - ramp[::-1, None] * tangent[0]
    after = pts[-1] + ramp[:, None] * tangent[-1]
    pts = np.concatenate([before, pts, after])
    s = np.concatenate([s[0] - ramp[::-1], s, s[-1] + ramp])
    tangent = np.concatenate([np.repeat(tangent[:1], count, 0), tangent, np.repeat(tangent[-1:], count, 0)])
    dn = np.concatenate([np.repeat(dn[:1], count, 0), dn, np.repeat(dn[-1:], count, 0)])
    right = _unit(np.cross(dn, tangent))
    up = np.cross(right, tangent)
    return RoadPath(s, pts, tangent, right, up, frame_s)


def _noise_texture(rng: np.random.Generator) -> np.ndarray:
    """Four tileable noise channels: fine grain, medium blobs, large patches, crack lines (zero crossings)."""
    def band(sigma: float) -> np.ndarray:
        field_ = gaussian_filter(rng.standard_normal((TEXTURE_SIZE, TEXTURE_SIZE)), sigma, mode='wrap')
        return field_ / field_.std()

    def stretch(x: np.ndarray) -> np.ndarray:
        lo, hi = np.percentile(x, [1, 99])
        return np.clip((x - lo) / (hi - lo), 0, 1)

    fine = stretch(band(0.8) + 0.5 * band(2.0))
    medium = stretch(band(5.0) + 0.4 * band(2.5))
    coarse = stretch(band(20.0) + 0.3 * band(8.0))
    ridge = band(3.0) - band(9.0) * 0.8
    cracks = np.exp(-(ridge / 0.12) ** 2) * (band(30.0) > 0.3)
    return (np.stack([fine, medium, coarse, cracks], axis=-1) * 255 + 0.5).astype(np.uint8)


def make_style(rng: np.random.Generator, up: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> Style:
    """Colours, markings, sun, sky, fog and exposure of one seed."""
    u = rng.uniform
    elevation, azimuth = np.radians(u(18, 60)), u(0, 2 * np.pi)
    sun = np.cos(elevation) * (np.cos(azimuth) * e1 + np.sin(azimuth) * e2) + np.sin(elevation) * up
    warm = u(-0.06, 0.06)
    zenith = np.array([0.25, 0.45, 0.80]) * u(0.8, 1.1) + u(-0.05, 0.05, 3)
    asphalt = u(0.28, 0.42) * np.array([1.0, 1.0, 1.04]) + u(-0.02, 0.02, 3)
    uniforms: dict[str, tuple[float, ...] | float] = {
        'sun_dir': tuple(sun), 'sun_col': tuple(np.array([1.0 + warm, 0.97, 0.92 - warm]) * u(0.65, 0.85)),
        'amb_col': tuple(np.array([0.50, 0.54, 0.62]) * u(0.5, 0.7)),
        'sky_zenith': tuple(np.clip(zenith, 0, 1)), 'sky_horizon': tuple(np.clip(u(0.75, 0.92) + u(-0.04, 0.04, 3),
                                                                                 0, 1)),
        'fog_density': u(0.0025, 0.006), 'cloud_cover': u(0.2, 0.7), 'gain': tuple(u(0.85, 1.15) * np.array(
            [1 + u(-0.07, 0.07), 1.0, 1 + u(-0.07, 0.07)])),
        'asphalt': tuple(asphalt), 'paint': tuple(np.full(3, u(0.80, 0.95))),
        'sidewalk': tuple(u(0.50, 0.68) * np.array([1.0, 0.97, 0.93]) + u(-0.03, 0.03, 3)),
        'grass': tuple(np.array([0.25, 0.42, 0.15]) * u(0.7, 1.2) + u(-0.04, 0.04, 3)),
        'dirt': tuple(np.array([0.45, 0.38, 0.28]) * u(0.8, 1.2)),
        'leaf': tuple(np.array([0.22, 0.38, 0.12]) * u(0.7, 1.2) + u(-0.03, 0.03, 3)),
        'dash': (u(2.0, 4.0), u(4.0, 9.0)), 'centre_line': float(rng.random() < 0.75),
        'tile': u(0.25, 0.6), 'noise_offset': tuple(u(0, 1, 2)),
        'up': tuple(up), 'e1': tuple(e1), 'e2': tuple(e2),
    }
    return Style(uniforms, _noise_texture(rng))


@dataclass(frozen=True)
class _Layout:
    """Per-seed road cross-section."""

    half_width: float
    sidewalk: float


def terrain_height(beyond: np.ndarray | float) -> np.ndarray:
    """Terrain height (m, relative to the road) ``beyond`` metres past the sidewalk: slightly lower, falling away."""
    beyond = np.asarray(beyond, float)
    return -0.06 - 0.02 * beyond - 0.0004 * beyond ** 2


def _pass_lift(hz: np.ndarray, s: np.ndarray, radius: float) -> np.ndarray:
    """Lift (m) of each path point: PASS_LIFT times the number of earlier passes within ``radius``."""
    tree = cKDTree(hz)
    lift = np.zeros(len(s))
    for i, near in enumerate(tree.query_ball_point(hz, radius)):
        earlier = np.sort(s[near][s[near] < s[i] - 4 * radius - 10])
        if len(earlier):
            lift[i] = PASS_LIFT * (1 + np.count_nonzero(np.diff(earlier) > 20.0))
    return lift


class _Street:
    """Builds the road, kerbs, sidewalks, terrain and objects of one seed along one path."""

    def __init__(self, path: RoadPath, rng: np.random.Generator, up: np.ndarray, e1: np.ndarray,
                 e2: np.ndarray) -> None:
        self.path, self.rng, self.up, self.e1, self.e2 = path, rng, up, e1, e2
        self.layout = _Layout(rng.uniform(3.5, 4.5), rng.uniform(2.2, 3.0))
        self.hz = np.column_stack([path.points @ e1, path.points @ e2])
        self.kd = cKDTree(self.hz)
        self.lift = _pass_lift(self.hz, path.s, 2 * (self.layout.half_width + self.layout.sidewalk))
        self.chunk = np.floor((path.s - path.s[0]) / CHUNK).astype(np.int64)
        th = path.tangent - (path.tangent @ up)[:, None] * up
        self.th = _unit(th)
        self.rh = np.cross(self.th, up)
        self.mesh = MeshBuilder()
        self.oid = 0

    # --- ribbons -------------------------------------------------------------------------------------------------
    def _surface(self, rows: np.ndarray, u: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Points (R, K, 3) at path indices ``rows``, lateral offsets ``u`` (K,) and heights ``h`` (K,) over the
        road."""
        p = self.path
        h = np.broadcast_to(h, (len(rows), len(u))) + self.lift[rows, None]
        return p.points[rows, None] + u[None, :, None] * p.right[rows, None] + h[..., None] * p.up[rows, None]

    def _grid(self, rows: np.ndarray, grid: np.ndarray, nrm: np.ndarray, material: Material, b: np.ndarray,
              keep: np.ndarray) -> None:
        """Quads between consecutive rows/columns of ``grid`` (R, K, 3) at path indices ``rows``; ``b`` (K,) the
        across coordinate, ``keep`` (R-1, K-1) which quads to emit, ``nrm`` (R, K, 3) vertex normals."""
        s = self.path.s[rows]
        i, k = np.nonzero(keep)
        corners = [(i, k), (i + 1, k), (i + 1, k + 1), (i, k), (i + 1, k + 1), (i, k + 1)]
        pos = np.stack([grid[r, c] for r, c in corners], axis=1)
        normals = np.stack([nrm[r, c] for r, c in corners], axis=1)
        attr = np.stack([np.column_stack([np.full(len(i), material), s[r], b[c], np.zeros(len(i))])
                         for r, c in corners], axis=1)
        self.mesh.add(pos.reshape(-1, 3, 3), normals.reshape(-1, 3, 3), np.ones(4), attr.reshape(-1, 3, 4),
                      np.repeat(self.chunk[rows[i]], 2))

    def _clear(self, pts: np.ndarray, radius: float) -> np.ndarray:
        """Whether each point (..., 3) is at least ``radius`` (horizontal) from every path point."""
        hz = np.stack([pts @ self.e1, pts @ self.e2], axis=-1)
        dist, _ = self.kd.query(hz.reshape(-1, 2), distance_upper_bound=radius)
        return np.isinf(dist).reshape(pts.shape[:-1])

    def _terrain_ceiling(self, pts: np.ndarray) -> np.ndarray:
        """Highest allowed terrain height (along ``up``) at each point (n, 3): below every road point j within
        CEILING_RADIUS by ``0.06 + CEILING_SLOPE * (distance beyond its sidewalk)``, 3 m below where it would lie
        on a road (within half a sidewalk of it); no other pass's terrain covers a road or rises in front of it."""
        hw, sw = self.layout.half_width, self.layout.sidewalk
        rows = self._rows(2.0)
        height = self.path.points[rows] @ self.up + self.lift[rows]
        hz = np.column_stack([pts @ self.e1, pts @ self.e2])
        pairs = cKDTree(hz).sparse_distance_matrix(cKDTree(self.hz[rows]), CEILING_RADIUS, output_type='ndarray')
        i, j, d = pairs['i'], pairs['j'], pairs['v']
        bound = np.where(d < hw + 0.5 * sw, height[j] - 3.0,
                         height[j] - 0.06 + CEILING_SLOPE * np.maximum(d - hw - sw, 0.0))
        ceiling = np.full(len(pts), np.inf)
        np.minimum.at(ceiling, i, bound)
        return ceiling

    def _rows(self, step: float) -> np.ndarray:
        """Path indices about ``step`` metres apart, first and last included."""
        count = len(self.path.s)
        spacing = max(1, int(round(step / np.median(np.diff(self.path.s)))))
        return np.unique(np.concatenate([np.arange(0, count, spacing), [count - 1]]))

    def ribbons(self) -> None:
        """Road, kerb faces, sidewalks (dropped where they would lie on another part of the road) and terrain
        (sunk where it would cover another part of the road)."""
        hw, sw = self.layout.half_width, self.layout.sidewalk
        p, rows, coarse = self.path, self._rows(RIBBON_STEP), self._rows(TERRAIN_STEP)
        up_n = np.repeat(p.up[rows, None], 2, axis=1)
        road = self._surface(rows, np.array([-hw, hw]), np.zeros(2))
        self._grid(rows, road, up_n, Material.ROAD, np.array([-hw, hw]), np.ones((len(rows) - 1, 1), bool))
        for side in (-1.0, 1.0):
            inner, outer = side * hw, side * (hw + sw)
            walk = self._surface(rows, np.array([inner, outer]), np.full(2, KERB))
            centre = (walk[:-1].mean(axis=1) + walk[1:].mean(axis=1)) / 2
            ok = (self._clear(walk[:-1], hw - 0.05).all(axis=1) & self._clear(walk[1:], hw - 0.05).all(axis=1)
                  & self._clear(centre, hw - 0.05))[:, None]
            self._grid(rows, walk, up_n, Material.SIDEWALK, np.array([inner, outer]), ok)
            for u, h0, h1, facing in ((inner, 0.0, KERB, -side), (outer, KERB, -0.5, side)):
                face = self._surface(rows, np.array([u, u]), np.array([h0, h1]))
                normal = np.repeat((facing * p.right[rows])[:, None], 2, axis=1)
                self._grid(rows, face, normal, Material.KERB, np.array([h0, h1]), ok)
            u = side * (hw + sw + TERRAIN_EDGES)
            ground = self._surface(coarse, u, terrain_height(TERRAIN_EDGES))
            ceiling = self._terrain_ceiling(ground.reshape(-1, 3)).reshape(ground.shape[:2])
            ground -= np.maximum(ground @ self.up - ceiling, 0.0)[..., None] * self.up
            normals = np.repeat(p.up[coarse, None], len(u), axis=1)
            self._grid(coarse, ground, normals, Material.TERRAIN, u, np.ones((len(coarse) - 1, len(u) - 1), bool))

    def hidden_ribbons(self, chunk_ids: np.ndarray) -> np.ndarray:
        """(N, K) per pose, the chunks whose ground (road, kerbs, sidewalks, terrain) and what stands on it (cars,
        poles) would float above or sink below the road around the camera: where two passes' road corridors overlap
        more than CONFLICT_HEIGHT apart in height (the ground truth does not close every loop in height: 3.2 m on
        09), the pass away from the camera (chunks not within WINDOW of the pose's arc length) is left out.
        Buildings and trees reach SINK into the ground and stay."""
        p, hw, sw = self.path, self.layout.half_width, self.layout.sidewalk
        height = p.points @ self.up + self.lift
        i, j = self.kd.query_pairs(hw + sw + 1.0, output_type='ndarray').T
        clash = (np.abs(p.s[i] - p.s[j]) > 60.0) & (np.abs(height[i] - height[j]) > CONFLICT_HEIGHT)
        index = {raw: k for k, raw in enumerate(chunk_ids)}
        conflict = np.zeros((len(chunk_ids), len(chunk_ids)), bool)
        for a, b in {(int(self.chunk[x]), int(self.chunk[y])) for x, y in zip(i[clash], j[clash])}:
            if a in index and b in index:
                conflict[index[a], index[b]] = conflict[index[b], index[a]] = True
        first = np.searchsorted(chunk_ids, np.floor((p.frame_s + WINDOW[0] - p.s[0]) / CHUNK))
        last = np.searchsorted(chunk_ids, np.floor((p.frame_s + WINDOW[1] - p.s[0]) / CHUNK), side='right')
        hidden = np.zeros((len(p.frame_s), len(chunk_ids)), bool)
        for n, (a, b) in enumerate(zip(first, last)):
            hidden[n] = conflict[a:b].any(axis=0)
            hidden[n, a:b] = False
        return hidden

    # --- objects -------------------------------------------------------------------------------------------------
    def _frame(self, s: float) -> int:
        return int(np.clip(np.searchsorted(self.path.s, s), 0, len(self.path.s) - 1))

    def _free(self, centre: np.ndarray, ax: np.ndarray, half: tuple[float, float]) -> bool:
        """Whether the footprint rectangle (centre, axis ``ax``, half extents along ax / across) keeps road half
        width + MARGIN from every path point (exact point-to-rectangle distance, horizontal)."""
        c = np.array([centre @ self.e1, centre @ self.e2])
        a = np.array([ax @ self.e1, ax @ self.e2])
        a /= np.linalg.norm(a)
        n = np.array([-a[1], a[0]])
        clearance = self.layout.half_width + MARGIN
        near = self.kd.query_ball_point(c, np.hypot(*half) + clearance)
        if not near:
            return True
        d = self.hz[near] - c
        da = np.maximum(np.abs(d @ a) - half[0], 0)
        dn = np.maximum(np.abs(d @ n) - half[1], 0)
        return bool(np.hypot(da, dn).min() >= clearance)

    def _anchor(self, s: float, offset: float, height: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """Base point at lateral ``offset`` (m, + right) and ``height`` over the road at arc length ``s``; the
        horizontal tangent and right there; the chunk."""
        i = self._frame(s)
        base = self.path.points[i] + offset * self.rh[i] + (height + self.lift[i]) * self.up
        return base, self.th[i], self.rh[i], int(self.chunk[i])

    def _next_id(self) -> float:
        self.oid += 1
        return float(self.oid % 4096)

    def buildings(self, s0: float, s1: float, side: float, setback: tuple[float, float], rows: int) -> None:
        """Rows of buildings on one side between arc lengths ``s0`` and ``s1``."""
        rng, hw, sw = self.rng, self.layout.half_width, self.layout.sidewalk
        s = s0 + rng.uniform(0, 6)
        while s < s1:
            length, depth = rng.uniform(8, 28), rng.uniform(8, 18)
            height = float(np.clip(rng.gamma(4.0, 3.2), 5, 25))
            front = hw + sw + rng.uniform(*setback)
            for row in range(rows):
                base, th, rh, chunk = self._anchor(s + length / 2, side * (front + depth / 2), -SINK)
                if self._free(base, th, (length / 2, depth / 2)):
                    colour = self._facade_colour()
                    self.mesh.box(base, th, rh, self.up, (length, depth, height + SINK), Material.FACADE,
                                  (*colour, height), self._next_id(), chunk, roof=Material.ROOF, b0=-SINK)
                front += depth + rng.uniform(6, 25)
                depth, height = rng.uniform(8, 18), float(np.clip(rng.gamma(4.0, 3.5), 5, 25))
            s += length + (rng.uniform(0, 4) if rng.random() < 0.6 else rng.uniform(8, 25))

    def _facade_colour(self) -> np.ndarray:
        rng = self.rng
        palette = np.array([[0.86, 0.84, 0.78], [0.90, 0.82, 0.62], [0.80, 0.60, 0.48], [0.62, 0.34, 0.26],
                            [0.70, 0.72, 0.74], [0.78, 0.74, 0.60], [0.55, 0.58, 0.62], [0.92, 0.90, 0.88]])
        return np.clip(palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.08) + rng.uniform(-0.04, 0.04, 3),
                       0, 1)

    def tree(self, s: float, offset: float, height: float, scale: float) -> None:
        """A trunk and a lumpy crown; its footprint is the crown's."""
        rng = self.rng
        radius = scale * rng.uniform(1.3, 2.6)
        trunk = scale * rng.uniform(1.8, 3.2)
        base, th, rh, chunk = self._anchor(s, offset, height - SINK)
        if not self._free(base, th, (radius, radius)):
            return
        oid = self._next_id()
        bark = np.array([0.33, 0.25, 0.18]) * rng.uniform(0.7, 1.2)
        width = 0.12 + 0.08 * scale
        self.mesh.box(base, th, rh, self.up, (width, width, trunk + SINK + radius * 0.5), Material.TRUNK,
                      (*bark, 0.0), oid, chunk, b0=-SINK)
        centre = base + self.up * (trunk + SINK + radius * rng.uniform(0.7, 0.95))
        self._crown(centre, np.array([radius, radius, radius * rng.uniform(0.8, 1.3)]), oid, chunk)

    def _crown(self, centre: np.ndarray, radii: np.ndarray, oid: float, chunk: int) -> None:
        unit = _icosphere()
        lumps = 1 - 0.25 * self.rng.uniform(0, 1, len(unit.vertices))  # inside the footprint radius
        v = unit.vertices * lumps[:, None]
        frame = np.stack([self.e1, self.e2, self.up])  # local axes -> world rows
        pts = centre + (v * radii) @ frame
        nrm = _unit(v / radii) @ frame
        tint = np.clip(1 + self.rng.uniform(-0.15, 0.15, 3), 0, 2)
        f = unit.faces
        attr = np.column_stack([np.full(len(v), Material.CROWN), np.zeros((len(v), 2)), np.full(len(v), oid)])
        self.mesh.add(pts[f], nrm[f], np.array([*tint, 0.0]), attr[f], np.full(len(f), chunk))

    def pole(self, s: float, offset: float, side: float) -> None:
        base, th, rh, chunk = self._anchor(s, offset, KERB)
        arm = 1.2
        if not self._free(base - side * rh * arm / 2, th, (0.2, arm / 2 + 0.1)):
            return
        oid, height = self._next_id(), self.rng.uniform(6.0, 8.5)
        grey = (*(np.full(3, self.rng.uniform(0.35, 0.6))), 0.0)
        self.mesh.box(base, th, rh, self.up, (0.16, 0.16, height), Material.PLAIN, grey, oid, chunk)
        self.mesh.box(base - side * rh * arm / 2 + self.up * (height - 0.2), th, rh, self.up, (0.12, arm, 0.12),
                      Material.PLAIN, grey, oid, chunk)

    def car(self, s: float, offset: float) -> None:
        rng = self.rng
        length, width = rng.uniform(3.8, 4.8), rng.uniform(1.65, 1.9)
        base, th, rh, chunk = self._anchor(s, offset, KERB)
        if not self._free(base, th, (length / 2, width / 2)):
            return
        paints = np.array([[0.85, 0.85, 0.86], [0.08, 0.08, 0.09], [0.55, 0.56, 0.58], [0.55, 0.08, 0.07],
                           [0.10, 0.18, 0.42], [0.22, 0.24, 0.26], [0.70, 0.68, 0.60]])
        paint = paints[rng.integers(len(paints))] * rng.uniform(0.9, 1.1)
        oid = self._next_id()
        dark = (0.05, 0.05, 0.05, 0.0)
        self.mesh.box(base, th, rh, self.up, (length * 0.9, width * 0.92, 0.35), Material.PLAIN, dark, oid, chunk)
        self.mesh.box(base + self.up * 0.3, th, rh, self.up, (length, width, 0.55), Material.CAR, (*paint, 0.0),
                      oid, chunk)
        cabin = base + self.up * 0.85 - th * length * rng.uniform(0.0, 0.1)
        self.mesh.box(cabin, th, rh, self.up, (length * rng.uniform(0.45, 0.6), width * 0.86, rng.uniform(0.45, 0.6)),
                      Material.GLASS, (*paint, 0.0), oid, chunk, roof=Material.CAR)

    def populate(self) -> None:
        """Zones along the path (urban, suburban, green), each side filled independently."""
        rng, hw, sw = self.rng, self.layout.half_width, self.layout.sidewalk
        s, end = self.path.s[0], self.path.s[-1]
        while s < end:
            zone_end = min(s + rng.uniform(120, 400), end)
            kind = rng.choice(['urban', 'suburban', 'green'], p=[0.45, 0.35, 0.2])
            for side in (-1.0, 1.0):
                if kind != 'green':
                    setback = (1.0, 6.0) if kind == 'urban' else (4.0, 18.0)
                    self.buildings(s, zone_end, side, setback, rows=2 if kind == 'urban' else 1)
                spacing = {'urban': 14.0, 'suburban': 9.0, 'green': 5.0}[kind]
                t = s + rng.uniform(0, spacing)
                while t < zone_end:
                    beyond = rng.uniform(1.5, 40.0) if kind == 'green' else rng.uniform(0.3, 2.5)
                    scale = rng.uniform(0.8, 1.5) if kind == 'green' else rng.uniform(0.7, 1.0)
                    self.tree(t, side * (hw + sw + beyond), float(terrain_height(beyond)), scale)
                    t += spacing * rng.uniform(0.6, 1.6)
                t = s + rng.uniform(0, 30)
                while t < zone_end:
                    self.pole(t, side * (hw + sw - 0.3), side)
                    t += rng.uniform(25, 45)
                if kind != 'green':
                    t = s + rng.uniform(0, 10)
                    while t < zone_end:
                        if rng.random() < (0.55 if kind == 'urban' else 0.35):
                            self.car(t, side * (hw + MARGIN + 0.05 + 0.95))
                        t += rng.uniform(5.0, 8.0)
            s = zone_end


@dataclass(frozen=True)
class _Sphere:
    vertices: np.ndarray
    faces: np.ndarray


def _icosphere() -> _Sphere:
    """Unit icosahedron subdivided once (42 vertices, 80 faces)."""
    g = (1 + 5 ** 0.5) / 2
    v = [(-1, g, 0), (1, g, 0), (-1, -g, 0), (1, -g, 0), (0, -1, g), (0, 1, g), (0, -1, -g), (0, 1, -g),
         (g, 0, -1), (g, 0, 1), (-g, 0, -1), (-g, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
             (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    middle: dict[tuple[int, int], int] = {}

    def mid(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in middle:
            verts.append(_unit(verts[a] + verts[b]))
            middle[key] = len(verts) - 1
        return middle[key]

    out = []
    for a, b, c in faces:
        ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
        out += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
    return _Sphere(np.array(verts), np.array(out))


def world_axes(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertical (minus the mean camera down axis) and two horizontal unit axes (e1 along the first camera's
    forward axis)."""
    up = _unit(-poses[:, :3, 1].mean(axis=0))
    e1 = _unit(poses[0, :3, 2] - (poses[0, :3, 2] @ up) * up)
    return up, e1, np.cross(up, e1)


def generate_world(poses: np.ndarray, seed: int | tuple[int, ...]) -> World:
    """The world of camera-0 poses (N, 4, 4) (a whole sequence) and ``seed`` (anything ``default_rng`` takes)."""
    rng = np.random.default_rng(seed)
    up, e1, e2 = world_axes(poses)
    style = make_style(rng, up, e1, e2)
    path = road_path(poses)
    street = _Street(path, rng, up, e1, e2)
    street.ribbons()
    street.populate()
    origin = np.round(path.points.mean(axis=0))
    world = street.mesh.build(origin, up, e1, e2, style, street.layout.half_width)
    world.hidden = street.hidden_ribbons(world.chunk_ids)
    return world


def marker_world(positions: np.ndarray, sizes: np.ndarray, right: np.ndarray, down: np.ndarray,
                 seed: int = 0) -> World:
    """Only unlit white squares (projection tests): centres ``positions`` (n, 3), sides ``sizes`` (n,) metres,
    spanned by the unit vectors ``right`` and ``down``."""
    rng = np.random.default_rng(seed)
    up = -_unit(down)
    e1 = _unit(right)
    e2 = np.cross(up, e1)
    mesh = MeshBuilder()
    normal = _unit(np.cross(right, down))
    for position, size in zip(np.atleast_2d(positions), np.atleast_1d(sizes)):
        h, v = right * size / 2, down * size / 2
        quad = np.array([position - h - v, position + h - v, position + h + v, position - h + v])
        mesh.add(quad[[0, 1, 2, 0, 2, 3]].reshape(2, 3, 3), np.broadcast_to(normal, (2, 3, 3)), np.ones(4),
                 np.array([Material.MARKER, 0, 0, 0], float), np.zeros(2))
    return mesh.build(np.round(np.atleast_2d(positions)[0]), up, e1, e2, make_style(rng, up, e1, e2), 4.0)
