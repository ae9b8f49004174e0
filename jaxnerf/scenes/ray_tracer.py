"""The built-in scene's objects (spheres and boxes, optionally textured with value noise)
and their images, ray-cast analytically in plain numpy.

The tracer shares no code with the NeRF model, so its images are an independent ground
truth: a bug in the NeRF ray generation or volume rendering cannot cancel out against the
same bug in the data. Cameras use the OpenGL frame (they look down their -z axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _unit(v: tuple[float, float, float]) -> tuple[float, float, float]:
    n = float(np.linalg.norm(v))
    return (v[0] / n, v[1] / n, v[2] / n)


# Directional light, pointing from surfaces towards the light (from above, front right).
LIGHT_DIR = _unit((0.45, -0.35, 0.85))
AMBIENT = 0.25
DIFFUSE = 0.75
# Kept small so colours stay mostly diffuse (NeRF models view dependence only weakly).
SPECULAR = 0.25
SHININESS = 32.0

# Offsets shadow-ray origins off the surface so a surface does not shadow itself.
_SHADOW_OFFSET = 1e-4
_T_EPS = 1e-6
_CHUNK_RAYS = 1 << 16


@dataclass(frozen=True)
class Sphere:
    """Sphere; with `color2` set it gets a checkerboard in spherical coordinates."""

    center: tuple[float, float, float]
    radius: float
    color: tuple[float, float, float]
    color2: tuple[float, float, float] | None = None
    checker_cells: tuple[int, int] = (8, 4)  # cells around the azimuth, cells pole to pole


@dataclass(frozen=True)
class Box:
    """Axis-aligned box; with `color2` set each face gets a checkerboard of `cell` sized squares."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    color: tuple[float, float, float]
    color2: tuple[float, float, float] | None = None
    cell: float = 0.2


# The same for every seed (the seed only drives the camera draws). Everything lies within
# radius ~1.3 of the origin so the Blender near/far bounds 2..6 hold at camera radius 4.
SCENE_OBJECTS: tuple[Sphere | Box, ...] = (
    # Checkered ground slab.
    Box(
        lo=(-0.8, -0.8, -0.6), hi=(0.8, 0.8, -0.5), color=(0.8, 0.8, 0.75), color2=(0.3, 0.32, 0.38)
    ),
    # Large red/yellow checkered sphere resting on the slab; it contains the origin, so every
    # camera looking at the origin sees it in the image centre.
    Sphere(center=(0.0, 0.0, -0.05), radius=0.45, color=(0.85, 0.15, 0.1), color2=(0.95, 0.8, 0.2)),
    Sphere(center=(0.5, 0.5, -0.28), radius=0.22, color=(0.15, 0.3, 0.85)),
    Box(lo=(-0.78, -0.35, -0.5), hi=(-0.5, 0.2, 0.1), color=(0.2, 0.7, 0.3)),
    Box(lo=(0.25, -0.65, -0.5), hi=(0.55, -0.35, -0.2), color=(0.1, 0.75, 0.8)),
    # Floating magenta sphere, the highest object, so nothing ever shadows it.
    Sphere(center=(0.35, -0.45, 0.45), radius=0.18, color=(0.8, 0.2, 0.75)),
)


def intersect_sphere(
    origins: np.ndarray, directions: np.ndarray, center: np.ndarray, radius: float
) -> np.ndarray:
    """Nearest hit distance along rays, `inf` where they miss.

    origins: [N, 3] float, ray origins.
    directions: [N, 3] float, unit ray directions.
    center: [3] float, sphere centre.
    Returns [N] float, ray parameter t > 0 of the nearest hit.
    """
    oc = origins - center
    b = np.einsum("ij,ij->i", oc, directions)
    c = np.einsum("ij,ij->i", oc, oc) - radius * radius
    disc = b * b - c
    root = np.sqrt(np.maximum(disc, 0.0))
    t_near = -b - root
    t_far = -b + root
    # Rays starting inside the sphere hit it on the way out.
    t = np.where(t_near > _T_EPS, t_near, np.where(t_far > _T_EPS, t_far, np.inf))
    return np.where(disc >= 0.0, t, np.inf)


def intersect_box(
    origins: np.ndarray, directions: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """Nearest hit distance along rays with an axis-aligned box (slab method), `inf` on a miss.

    origins: [N, 3] float, ray origins.
    directions: [N, 3] float, unit ray directions.
    lo, hi: [3] float, box corners.
    Returns [N] float, ray parameter t > 0 of the nearest hit.
    """
    # Axis-parallel rays would give 0 * inf = nan at a slab boundary; a tiny direction component
    # gives the same answer without nans.
    safe = np.where(np.abs(directions) < 1e-12, np.copysign(1e-12, directions), directions)
    t_enter = np.full(origins.shape[0], -np.inf)
    t_exit = np.full(origins.shape[0], np.inf)
    # One axis at a time: numpy reductions over a trailing axis of length 3 are slow.
    for axis in range(3):
        inv = 1.0 / safe[:, axis]
        t1 = (lo[axis] - origins[:, axis]) * inv
        t2 = (hi[axis] - origins[:, axis]) * inv
        t_enter = np.maximum(t_enter, np.minimum(t1, t2))
        t_exit = np.minimum(t_exit, np.maximum(t1, t2))
    hit = (t_exit >= t_enter) & (t_exit > _T_EPS)
    t = np.where(t_enter > _T_EPS, t_enter, t_exit)
    return np.where(hit, t, np.inf)


def box_normals(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Outward face normals at points on a box surface.

    points: [N, 3] float, points on the surface.
    Returns [N, 3] float, unit normals along the axis of the face each point lies on.
    """
    center = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    local = (points - center) / half
    axis = np.argmax(np.abs(local), axis=-1)
    normals = np.zeros_like(points)
    rows = np.arange(points.shape[0])
    normals[rows, axis] = np.sign(local[rows, axis])
    return normals


def _intersect(obj: Sphere | Box, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    if isinstance(obj, Sphere):
        return intersect_sphere(origins, directions, np.asarray(obj.center), obj.radius)
    return intersect_box(origins, directions, np.asarray(obj.lo), np.asarray(obj.hi))


def _surface(obj: Sphere | Box, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normals [N, 3] and albedo [N, 3] at points [N, 3] on the object's surface."""
    color = np.asarray(obj.color, dtype=np.float64)
    if isinstance(obj, Sphere):
        normals = (points - np.asarray(obj.center)) / obj.radius
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        if obj.color2 is None:
            return normals, np.broadcast_to(color, points.shape)
        n_az, n_polar = obj.checker_cells
        azimuth = np.arctan2(normals[:, 1], normals[:, 0]) + np.pi
        polar = np.arccos(np.clip(normals[:, 2], -1.0, 1.0))
        cell_az = np.floor(azimuth / (2.0 * np.pi) * n_az).astype(np.int64)
        cell_polar = np.floor(polar / np.pi * n_polar).astype(np.int64)
        odd = (cell_az + cell_polar) % 2 == 1
    else:
        lo = np.asarray(obj.lo, dtype=np.float64)
        normals = box_normals(points, lo, np.asarray(obj.hi, dtype=np.float64))
        if obj.color2 is None:
            return normals, np.broadcast_to(color, points.shape)
        cells = np.floor((points - lo) / obj.cell).astype(np.int64)
        # The coordinate along the normal sits exactly on a cell boundary at the lo face, so it
        # would flicker between cells; only the two in-face coordinates define the pattern.
        cells[normals != 0.0] = 0
        odd = cells.sum(axis=-1) % 2 == 1
    albedo = np.where(odd[:, None], np.asarray(obj.color2, dtype=np.float64), color)
    return normals, albedo


# The textured option's albedo: value noise of the world position over a few octaves,
# non-periodic and multi-scale, so that structure from motion finds features to match
# (the flat colours and small periodic checkers of the plain scene give SIFT little).
TEXTURE_OCTAVES = 5
TEXTURE_BASE_FREQUENCY = 4.0  # Lattice cells per world unit of the coarsest octave.
TEXTURE_GAIN = 0.7  # Each octave's amplitude over the last's: fine detail stays strong.


def _lattice_hash(cells: np.ndarray) -> np.ndarray:
    """[N, 3] int64 lattice cells -> [N] float64 in [0, 1), a fixed pseudo-random value
    per cell (splitmix64 of the cell's coordinates)."""
    c = cells.astype(np.uint64)
    with np.errstate(over="ignore"):
        x = c[:, 0] * np.uint64(0x9E3779B97F4A7C15)
        x ^= c[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F) + np.uint64(0x165667B19E3779F9)
        x ^= c[:, 2] * np.uint64(0x27D4EB2F165667C5)
        x ^= x >> np.uint64(30)
        x *= np.uint64(0xBF58476D1CE4E5B9)
        x ^= x >> np.uint64(27)
        x *= np.uint64(0x94D049BB133111EB)
        x ^= x >> np.uint64(31)
    return (x >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def value_noise(points: np.ndarray) -> np.ndarray:
    """Multi-octave value noise of points [N, 3] -> [N] float64 in [0, 1]: each octave
    interpolates per-cell random values smoothly (smoothstep, trilinear) on a lattice
    twice as fine as the last, each TEXTURE_GAIN times as strong."""
    total = np.zeros(points.shape[0])
    weight_sum = 0.0
    for octave in range(TEXTURE_OCTAVES):
        # Offsets keep the octaves' lattices from sharing corners.
        p = points * (TEXTURE_BASE_FREQUENCY * 2.0**octave) + 7.31 * octave
        base = np.floor(p)
        t = p - base
        smooth = t * t * (3.0 - 2.0 * t)
        value = np.zeros(points.shape[0])
        for corner in np.ndindex(2, 2, 2):
            offset = np.asarray(corner)
            w = np.prod(np.where(offset == 1, smooth, 1.0 - smooth), axis=-1)
            value += w * _lattice_hash(base.astype(np.int64) + offset)
        amplitude = TEXTURE_GAIN**octave
        total += amplitude * value
        weight_sum += amplitude
    return total / weight_sum


# The textured scene also stands on a wide ground (inside the occupancy grid's default
# box [-1.5, 1.5]^3): features around the objects, at many depths, that pin down the
# cameras' poses and focal length in structure from motion.
TEXTURED_GROUND = Box(lo=(-1.4, -1.4, -0.64), hi=(1.4, 1.4, -0.6), color=(0.7, 0.62, 0.5))


# The scene with a background: the objects inside a textured sphere (a room, a garden)
# three times as far from them as the cameras, unlit (its colour is its own). Its
# texture is coarser than the objects' (the coarsest cells half a unit wide, some 10
# pixels of a 200x200 view at that distance), so a view resolves it, and two colours by
# height (a floor below the horizon, walls above it) tell up from down.
BACKDROP_RADIUS = 12.0
BACKDROP_FREQUENCY = 0.5  # Scales the points: coarsest cells 1 / (0.5 * 4) units wide.
BACKDROP_FLOOR = (0.45, 0.36, 0.28)
BACKDROP_WALL = (0.55, 0.68, 0.85)


def sphere_exit_points(origins: np.ndarray, directions: np.ndarray, radius: float) -> np.ndarray:
    """Where rays [N, 3] (origins inside, unit directions) leave the sphere of `radius`
    about the origin: [N, 3]."""
    b = np.einsum("ij,ij->i", origins, directions)
    c = np.einsum("ij,ij->i", origins, origins) - radius**2
    t = -b + np.sqrt(np.maximum(b * b - c, 0.0))  # The far root: c < 0 inside.
    return origins + t[:, None] * directions


def backdrop_color(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """The backdrop's colour [N, 3] where rays [N, 3] (origins inside the sphere, unit
    directions) leave its sphere of radius BACKDROP_RADIUS."""
    points = sphere_exit_points(origins, directions, BACKDROP_RADIUS)
    noise = value_noise(points * BACKDROP_FREQUENCY)
    contrast = np.clip(0.5 + 2.5 * (noise - 0.5), 0.0, 1.0)
    height = np.clip(0.5 + points[:, 2] / (0.2 * BACKDROP_RADIUS), 0.0, 1.0)[:, None]
    base = (1.0 - height) * np.asarray(BACKDROP_FLOOR) + height * np.asarray(BACKDROP_WALL)
    return np.clip(base * (0.3 + 1.4 * contrast)[:, None], 0.0, 1.0)


def mirrored_repeat(u: np.ndarray) -> np.ndarray:
    """Texture coordinates [...] repeated and mirrored into [0, 1]: 0..1 forwards, 1..2
    backwards, and so on, so that a photo tiled this way has no seams."""
    folded = np.mod(u, 2.0)
    return np.where(folded > 1.0, 2.0 - folded, folded)


def bilinear_lookup(image: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """image [H, W, C] read at fractional pixel positions rows, cols [N] (0 the first
    pixel's centre, H - 1 the last's; clamped to the image): [N, C]."""
    height, width = image.shape[:2]
    rows = np.clip(rows, 0.0, height - 1.0)
    cols = np.clip(cols, 0.0, width - 1.0)
    r0 = np.minimum(np.floor(rows).astype(np.int64), height - 2 if height > 1 else 0)
    c0 = np.minimum(np.floor(cols).astype(np.int64), width - 2 if width > 1 else 0)
    r1, c1 = np.minimum(r0 + 1, height - 1), np.minimum(c0 + 1, width - 1)
    fr, fc = (rows - r0)[:, None], (cols - c0)[:, None]
    top = (1.0 - fc) * image[r0, c0] + fc * image[r0, c1]
    bottom = (1.0 - fc) * image[r1, c0] + fc * image[r1, c1]
    return (1.0 - fr) * top + fr * bottom


def photo_backdrop_color(
    origins: np.ndarray, directions: np.ndarray, photo: np.ndarray, radius: float,
    repeats: tuple[float, float] = (4.0, 2.0),
) -> np.ndarray:  # fmt: skip
    """The colour [N, 3] where rays [N, 3] (origins inside, unit directions) leave a
    sphere of `radius` about the origin, its inside papered with `photo` [H, W, 3]:
    longitude (about +z) and latitude mapped to the photo's columns and rows, tiled
    repeats[0] times around and repeats[1] times from pole to pole, mirrored at every
    seam (mirrored_repeat)."""
    points = sphere_exit_points(origins, directions, radius)
    longitude = np.arctan2(points[:, 1], points[:, 0])  # (-pi, pi]
    latitude = np.arcsin(np.clip(points[:, 2] / radius, -1.0, 1.0))  # [-pi/2, pi/2]
    u = mirrored_repeat((longitude + np.pi) / (2.0 * np.pi) * repeats[0])
    v = mirrored_repeat((np.pi / 2.0 - latitude) / np.pi * repeats[1])
    height, width = photo.shape[:2]
    return bilinear_lookup(photo, v * (height - 1), u * (width - 1))


def _objects(textured: bool) -> tuple[Sphere | Box, ...]:
    return SCENE_OBJECTS + (TEXTURED_GROUND,) if textured else SCENE_OBJECTS


def _nearest_hit(
    origins: np.ndarray, directions: np.ndarray, textured: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Distance [N] (inf on a miss) and index [N] into _objects(textured) of the nearest
    hit."""
    t_all = np.stack([_intersect(obj, origins, directions) for obj in _objects(textured)])
    index = np.argmin(t_all, axis=0)
    return t_all[index, np.arange(origins.shape[0])], index


def _trace(
    origins: np.ndarray, directions: np.ndarray, textured: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Shaded colour [N, 3] and hit mask [N] bool for rays [N, 3] (unit directions);
    textured: the albedo modulated by value_noise of the hit point."""
    t, index = _nearest_hit(origins, directions, textured)
    hit = np.isfinite(t)
    rgb = np.zeros_like(origins)
    if not hit.any():
        return rgb, hit
    o, d, t, index = origins[hit], directions[hit], t[hit], index[hit]
    points = o + t[:, None] * d
    normals = np.empty_like(points)
    albedo = np.empty_like(points)
    for k, obj in enumerate(_objects(textured)):
        sel = index == k
        if sel.any():
            normals[sel], albedo[sel] = _surface(obj, points[sel])
    if textured:
        # Sums of octaves bunch around 0.5: stretched, dark to bright spots.
        contrast = np.clip(0.5 + 2.5 * (value_noise(points) - 0.5), 0.0, 1.0)
        albedo = np.clip(albedo * (0.2 + 1.6 * contrast)[:, None], 0.0, 1.0)

    light = np.asarray(LIGHT_DIR)
    n_dot_l = normals @ light
    lit = n_dot_l > 0.0
    if lit.any():
        shadow_o = points[lit] + _SHADOW_OFFSET * normals[lit]
        shadow_t, _ = _nearest_hit(shadow_o, np.broadcast_to(light, shadow_o.shape), textured)
        lit[lit] = ~np.isfinite(shadow_t)
    half = light - d
    half /= np.linalg.norm(half, axis=-1, keepdims=True)
    n_dot_h = np.maximum(np.einsum("ij,ij->i", normals, half), 0.0)
    diffuse = DIFFUSE * np.where(lit, n_dot_l, 0.0)
    specular = SPECULAR * np.where(lit, n_dot_h**SHININESS, 0.0)
    shaded = albedo * (AMBIENT + diffuse)[:, None] + specular[:, None]
    rgb[hit] = np.clip(shaded, 0.0, 1.0)
    return rgb, hit


def render_scene_image(
    camera_to_world: np.ndarray,
    height: int,
    width: int,
    focal: float,
    supersample: int = 2,
    textured: bool = False,
    backdrop: bool = False,
) -> np.ndarray:
    """Ray-casts the built-in scene from one camera.

    camera_to_world: [4, 4] (or [3, 4]) float, camera-to-world pose, OpenGL camera axes.
    height, width: image size in pixels.
    focal: focal length in pixels.
    supersample: s; each pixel averages s * s evenly spread sub-pixel rays.
    textured: surfaces carry value noise (value_noise) for structure from motion.
    backdrop: rays that miss the objects meet the textured backdrop (backdrop_color):
      every pixel is opaque.
    Returns [height, width, 4] float32 RGBA in [0, 1], straight alpha, background alpha 0
      (alpha 1 everywhere with the backdrop).
    """
    pose = np.asarray(camera_to_world, dtype=np.float64)
    if pose.shape not in ((4, 4), (3, 4)):
        raise ValueError(f"camera_to_world must be [4, 4] or [3, 4], got {pose.shape}")
    if height < 1 or width < 1 or supersample < 1:
        raise ValueError("height, width and supersample must be >= 1")
    s = supersample
    offsets = (np.arange(s) + 0.5) / s
    # [H, W, s, s] sub-pixel coordinates; s = 1 gives the pixel centres.
    px = np.arange(width)[None, :, None, None] + offsets[None, None, None, :]
    py = np.arange(height)[:, None, None, None] + offsets[None, None, :, None]
    px, py = np.broadcast_arrays(px, py)
    dirs_cam = np.stack(
        [(px - 0.5 * width) / focal, -(py - 0.5 * height) / focal, -np.ones_like(px)], axis=-1
    ).reshape(-1, 3)
    dirs = dirs_cam @ pose[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    origins = np.broadcast_to(pose[:3, 3], dirs.shape)

    n = dirs.shape[0]
    rgb = np.empty((n, 3))
    hit = np.empty(n, dtype=bool)
    # Chunks bound the memory of the [objects, rays] temporaries for large images.
    for start in range(0, n, _CHUNK_RAYS):
        stop = min(start + _CHUNK_RAYS, n)
        rgb[start:stop], hit[start:stop] = _trace(
            origins[start:stop], dirs[start:stop], textured
        )
        if backdrop:
            missed = start + np.flatnonzero(~hit[start:stop])
            rgb[missed] = backdrop_color(origins[missed], dirs[missed])
            hit[start:stop] = True

    # Averaging premultiplied colour then dividing by alpha gives straight alpha whose edge
    # pixels keep the object's colour instead of fading towards the black background.
    coverage = hit.reshape(height, width, s * s).astype(np.float64)
    premult = (rgb.reshape(height, width, s * s, 3) * coverage[..., None]).mean(axis=2)
    alpha = coverage.mean(axis=2)
    straight = np.where(alpha[..., None] > 0.0, premult / np.maximum(alpha, 1e-12)[..., None], 0.0)
    return np.concatenate([straight, alpha[..., None]], axis=-1).astype(np.float32)
