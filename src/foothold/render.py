"""Offscreen pictures of the MuJoCo scene: frames, markers, PNG grids, GIFs (SPEC §4: "a
simulation that says otherwise must show why, with renders"; issue 16's trial renders and
issue 17's walking videos).

Rendering runs on ``mujoco.Renderer`` with an offscreen OpenGL context. On a headless machine
that context comes from EGL, chosen by the environment variable ``MUJOCO_GL=egl``, which MuJoCo
reads once, when ``mujoco`` is first imported (the ``foothold render`` commands and the test
suite set it when it is unset and there is no display). Without a usable context every entry
point raises :class:`GLContextError`, saying what to set.

Pieces:

* :func:`scene_spec` turns a physics scene (``foothold.sim.build_spec``) into a render scene:
  the same bodies and joints (qpos of one are qpos of the other) plus a terrain texture that
  colours each 5 mm cell by its height and draws the cell borders, a low sun that casts shadows
  (so steps and holes read), translucent feet (markers inside them stay visible) and a larger
  offscreen buffer. :func:`scene_model` builds and compiles it for a world grid.
* :class:`SceneRenderer` draws a model state from a :class:`Camera` (a world point looked at from
  azimuth / elevation / distance) with optional :class:`Marker` s (spheres or crosses added to the
  ``mjvScene`` as user geoms); :meth:`SceneRenderer.set_terrain` swaps the height-field data (and
  recolours the texture) for another world.
* :func:`write_png`, :func:`write_grid` (frames in rows and columns with a title, column titles
  and a caption per row) and :func:`write_gif` write images atomically.
* :func:`render_trajectory`: a qpos sequence (a walk) as an animated GIF whose camera follows
  the trunk.

Frames are (H, W, 3) uint8 arrays. World frame, metres, throughout.
"""

from __future__ import annotations

import copy
import io
import os
from pathlib import Path
from typing import NamedTuple, Sequence

import mujoco
import numpy as np

from foothold import robot, runs

TERRAIN_TEXTURE = "terrain_shade"  # name of the height-colour texture scene_spec adds
FOOT_RGBA = (0.82, 0.84, 0.88, 0.45)  # translucent feet in render scenes
OFFSCREEN = (1600, 1200)  # px, the largest frame a render scene allows (width, height)
GREEN = (0.1, 0.85, 0.2, 1.0)
RED = (0.95, 0.1, 0.1, 1.0)
ORANGE = (1.0, 0.6, 0.0, 1.0)


class RenderError(RuntimeError):
    """A picture cannot be made as asked (bad frame size, unknown marker shape, ...)."""


class GLContextError(RenderError):
    """No OpenGL context can be created for offscreen rendering."""


def _gl_advice() -> str:
    current = os.environ.get("MUJOCO_GL")
    shown = "unset" if current is None else repr(current)
    return (f"MUJOCO_GL is {shown}. On a machine without a display set MUJOCO_GL=egl (EGL, "
            "GPU or Mesa) in the environment before Python starts, e.g. "
            "`MUJOCO_GL=egl foothold render ...`; MuJoCo reads it once, at `import mujoco`. "
            "With a display, MUJOCO_GL=glfw. OSMesa needs libOSMesa installed.")


def check_gl() -> None:
    """Raises :class:`GLContextError` unless an offscreen OpenGL context can be made here (a
    one-pixel render of an empty model)."""
    model = mujoco.MjModel.from_xml_string("<mujoco/>")
    renderer = _make_renderer(model, 1, 1)
    renderer.close()


def _make_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    buffer = (model.vis.global_.offwidth, model.vis.global_.offheight)
    if not (0 < width <= buffer[0] and 0 < height <= buffer[1]):
        raise RenderError(f"frame {width} x {height} px does not fit the model's offscreen buffer "
                          f"{buffer[0]} x {buffer[1]} px (visual/global offwidth, offheight; "
                          f"scene_model allows {OFFSCREEN[0]} x {OFFSCREEN[1]})")
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # FatalError, ImportError, OpenGL errors: all mean "no context"
        raise GLContextError(f"cannot create an OpenGL context for offscreen rendering "
                             f"({type(exc).__name__}: {exc}). {_gl_advice()}") from exc


# --- render scenes ----------------------------------------------------------------------------

def scene_spec(spec: mujoco.MjSpec, *, hfield: str = "terrain", geom: str = "terrain",
               feet: Sequence[str] = tuple(f"{leg}_foot" for leg in robot.LEGS),
               see_through: Sequence[str] = (), texels_per_cell: int | None = None) -> mujoco.MjSpec:
    """Adds what pictures need to a physics scene spec, in place, and returns it: a texture on
    height field ``hfield`` (drawn by geom ``geom``) that :class:`SceneRenderer` colours by cell
    height, a shadow-casting sun, translucent ``feet`` (markers inside stay visible), geoms
    ``see_through`` made faint (alpha 0.3: the tibias in close-ups of their feet) and a larger
    offscreen buffer. Nothing here changes the physics; the model keeps the same qpos layout.

    ``texels_per_cell``: texture resolution (default: 8, fewer past 2048 texels a side; cell
    borders are drawn from 4 up, so pass 2 for overviews of large terrains)."""
    field = spec.hfield(hfield)
    if field is None or spec.geom(geom) is None:
        raise RenderError(f"the spec has no height field {hfield!r} drawn by geom {geom!r}")
    cells = max(field.nrow, field.ncol) - 1
    tpc = texels_per_cell or int(np.clip(2048 // max(cells, 1), 1, 8))
    texture = spec.add_texture(name=TERRAIN_TEXTURE, type=mujoco.mjtTexture.mjTEXTURE_2D,
                               width=(field.ncol - 1) * tpc, height=(field.nrow - 1) * tpc, nchannel=3)
    texture.data = bytes((field.ncol - 1) * tpc * (field.nrow - 1) * tpc * 3)  # coloured per world
    material = spec.add_material(name=TERRAIN_TEXTURE, specular=0.1, shininess=0.1)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = TERRAIN_TEXTURE
    spec.geom(geom).material = TERRAIN_TEXTURE
    spec.geom(geom).rgba = [1, 1, 1, 1]  # a geom colour would tint the texture
    for light in spec.lights:  # the scene's own lights (the robot's overhead lamp): dim, no shadows
        light.diffuse = [0.15, 0.15, 0.15]
        light.castshadow = False
    spec.worldbody.add_light(name="sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                             pos=[0, 0, 1], dir=_unit([0.45, 0.3, -0.84]), castshadow=True,
                             diffuse=[0.55, 0.55, 0.53], specular=[0.1, 0.1, 0.1])
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.diffuse = [0.2, 0.2, 0.2]
    spec.visual.headlight.specular = [0.05, 0.05, 0.05]
    spec.visual.quality.shadowsize = 2048
    spec.visual.quality.offsamples = 4
    spec.visual.map.znear = 0.002  # of the extent: close-ups a few cm from a foot
    spec.visual.global_.offwidth, spec.visual.global_.offheight = OFFSCREEN
    for name in feet:
        if (foot := spec.geom(name)) is not None:
            foot.rgba = list(FOOT_RGBA)
    for name in see_through:
        if (link := spec.geom(name)) is None:
            raise RenderError(f"the spec has no geom {name!r} to make see-through")
        link.rgba = [*list(link.rgba)[:3], 0.3]
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=[0.62, 0.7, 0.8],
                     rgb2=[0.95, 0.95, 0.95], width=64, height=64)
    return spec


def scene_model(world_shape: tuple[int, int], cell: float, origin: tuple[float, float],
                sim_config=None, z_range=None, **options) -> mujoco.MjModel:
    """The render twin of ``foothold.sim.build_model(world_shape, cell, origin, sim_config,
    z_range)``: the same robot and height field (qpos carry over) with :func:`scene_spec`'s
    additions (``options``: its keywords)."""
    from foothold import sim

    config = sim.SimConfig() if sim_config is None else sim_config
    spec = sim.build_spec(tuple(world_shape), float(cell), tuple(origin), config,
                          sim.Z_RANGE if z_range is None else tuple(z_range))
    return scene_spec(spec, **options).compile()


def _unit(v) -> list[float]:
    v = np.asarray(v, np.float64)
    return list(v / np.linalg.norm(v))


# --- camera and markers -----------------------------------------------------------------------

class Camera(NamedTuple):
    """A free camera looking at world point ``lookat`` (m) from ``distance`` (m), at
    ``azimuth`` (deg, the horizontal direction it looks along, counter-clockwise from +x) and
    ``elevation`` (deg, negative: looking down), as MuJoCo's ``mjvCamera``."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float = 90.0
    elevation: float = -35.0

    def mjv(self) -> mujoco.MjvCamera:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = np.asarray(self.lookat, np.float64)
        cam.distance, cam.azimuth, cam.elevation = self.distance, self.azimuth, self.elevation
        return cam

    def project(self, points, width: int, height: int, fovy: float = 45.0) -> np.ndarray:
        """Pixel (row, col) of world points ``(..., 3)`` in a ``width`` x ``height`` frame of
        this camera with vertical field of view ``fovy`` (deg, the model's
        ``vis.global_.fovy``); NaN behind the camera."""
        az, el = np.radians(self.azimuth), np.radians(self.elevation)
        forward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        right = np.array([np.sin(az), -np.cos(az), 0.0])
        up = np.cross(right, forward)
        eye = np.asarray(self.lookat, np.float64) - self.distance * forward
        rel = np.asarray(points, np.float64) - eye
        depth = rel @ forward
        scale = (height / 2) / np.tan(np.radians(fovy) / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            col = width / 2 + scale * (rel @ right) / depth
            row = height / 2 - scale * (rel @ up) / depth
        out = np.stack([row, col], axis=-1)
        out[depth <= 0] = np.nan
        return out


class Marker(NamedTuple):
    """A user geom drawn into a frame at ``pos`` (m), colour ``rgba``: a sphere of radius
    ``size`` ("sphere"), a cross of three bars of half-length ``size`` along the world axes
    ("cross"), or a flat cross along the two horizontal diagonals ("xcross", which stays
    readable where it coincides with a "cross"); ``width``: bar radius (m, default size / 14)."""

    pos: tuple[float, float, float]
    rgba: tuple[float, float, float, float] = RED
    size: float = 0.0015
    shape: str = "sphere"
    width: float | None = None


MARKER_SHAPES = ("sphere", "cross", "xcross")
_BARS = {"sphere": [None], "cross": list(np.eye(3)),
         "xcross": [np.array([1.0, 1.0, 0.0]) / np.sqrt(2), np.array([1.0, -1.0, 0.0]) / np.sqrt(2)]}


def _add_marker(scene: mujoco.MjvScene, marker: Marker) -> None:
    if marker.shape not in MARKER_SHAPES:
        raise RenderError(f"marker shape must be one of {MARKER_SHAPES}, got {marker.shape!r}")
    pos = np.asarray(marker.pos, np.float64)
    rgba = np.asarray(marker.rgba, np.float32)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)) or rgba.shape != (4,):
        raise RenderError(f"a marker needs a finite pos (3,) and rgba (4,), got {marker.pos}, {marker.rgba}")
    bars = _BARS[marker.shape]
    if scene.ngeom + len(bars) > scene.maxgeom:
        raise RenderError(f"the scene holds at most {scene.maxgeom} geoms; too many markers")
    for axis in bars:
        geom = scene.geoms[scene.ngeom]
        if axis is None:
            mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_SPHERE, np.array([marker.size, 0, 0]),
                                pos, np.eye(3).ravel(), rgba)
        else:
            mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3),
                                np.eye(3).ravel(), rgba)
            width = marker.size / 14 if marker.width is None else marker.width
            mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, width,
                                 pos - marker.size * axis, pos + marker.size * axis)
        scene.ngeom += 1


# --- the renderer -----------------------------------------------------------------------------

class SceneRenderer:
    """Offscreen frames of one model (a private copy of it): ``render(state, camera, markers)``.

    ``state`` is an ``MjData`` of a model with the same qpos layout, or a qpos vector; the
    renderer computes the kinematics itself. Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, model: mujoco.MjModel, width: int = 480, height: int = 360, *,
                 shadow_radius: float = 0.12, shadows: bool = True):
        self.model = copy.copy(model)
        self.width, self.height = int(width), int(height)
        # the sun's shadow map covers +-shadow_radius (m) around the camera's look-at point:
        # its resolution is spread over that square only (no shadow acne in close-ups)
        self.model.vis.map.shadowclip = shadow_radius / max(self.model.stat.extent, 1e-9)
        self._sun = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_LIGHT, "sun")
        if self._sun >= 0 and not shadows:  # the shadow pass costs about a frame on a software renderer
            self.model.light_castshadow[self._sun] = False
        self._sun_height = 0.5  # m above the look-at point, along the sun's direction
        self._data = mujoco.MjData(self.model)
        self._renderer = None
        self._texture = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_TEXTURE, TERRAIN_TEXTURE)
        self._colour_terrain()
        self._closed = False

    def __enter__(self) -> "SceneRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._release()
        self._closed = True

    def _release(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def set_terrain(self, hfield_data: np.ndarray, hfield: int = 0) -> None:
        """Replaces the normalised data of height field ``hfield`` (``nrow * ncol`` values in
        [0, 1], as ``foothold.sim.hfield_batch`` gives) and recolours the terrain texture."""
        adr, n = self.model.hfield_adr[hfield], self.model.hfield_nrow[hfield] * self.model.hfield_ncol[hfield]
        data = np.asarray(hfield_data, np.float32).ravel()
        if data.size != n or not np.all(np.isfinite(data)):
            raise RenderError(f"hfield data must be {n} finite values, got {data.size}")
        self.model.hfield_data[adr:adr + n] = data
        self._colour_terrain(hfield)
        # The GL context holds its own copies of height fields and textures. mujoco.Renderer
        # has no public upload; where its context is reachable, upload the two into it (ms),
        # else a new context is made at the next render (far slower on a software renderer).
        gl, context = (getattr(self._renderer, name, None) for name in ("_gl_context", "_mjr_context"))
        if context is None:
            self._release()
            return
        if gl is not None:
            gl.make_current()
        mujoco.mjr_uploadHField(self.model, context, hfield)
        if self._texture >= 0:
            mujoco.mjr_uploadTexture(self.model, context, self._texture)

    def render(self, state, camera: Camera, markers: Sequence[Marker] = ()) -> np.ndarray:
        """One (height, width, 3) uint8 frame of ``state`` seen by ``camera`` with ``markers``."""
        if self._closed:
            raise RenderError("this SceneRenderer is closed")
        if self._renderer is None:
            self._renderer = _make_renderer(self.model, self.width, self.height)
        if isinstance(state, mujoco.MjData):
            qpos = state.qpos
        else:
            qpos = np.asarray(state, np.float64)
        if qpos.shape != (self.model.nq,):
            raise RenderError(f"qpos must be ({self.model.nq},), got {qpos.shape}")
        if self._sun >= 0:
            direction = self.model.light_dir[self._sun]
            self.model.light_pos[self._sun] = np.asarray(camera.lookat) - direction * self._sun_height / max(-direction[2], 0.1)
        self._data.qpos[:] = qpos
        mujoco.mj_forward(self.model, self._data)
        self._renderer.update_scene(self._data, camera.mjv())
        for marker in markers:
            _add_marker(self._renderer.scene, marker)
        return self._renderer.render()

    def project(self, camera: Camera, points) -> np.ndarray:
        """Pixel (row, col) of world points in this renderer's frames (:meth:`Camera.project`)."""
        return camera.project(points, self.width, self.height, float(self.model.vis.global_.fovy))

    def _colour_terrain(self, hfield: int = 0) -> None:
        if self._texture < 0 or self.model.nhfield == 0:
            return
        geoms = np.flatnonzero((self.model.geom_type == mujoco.mjtGeom.mjGEOM_HFIELD)
                               & (self.model.geom_dataid == hfield))
        base = float(self.model.geom_pos[geoms[0], 2]) if geoms.size else 0.0
        nrow, ncol = self.model.hfield_nrow[hfield], self.model.hfield_ncol[hfield]
        adr = self.model.hfield_adr[hfield]
        z = base + self.model.hfield_size[hfield, 2] * self.model.hfield_data[adr:adr + nrow * ncol].reshape(nrow, ncol)
        tex = self._texture
        width, height = self.model.tex_width[tex], self.model.tex_height[tex]
        image = terrain_colours(z, width, height)
        start = self.model.tex_adr[tex]
        self.model.tex_data[start:start + image.size] = image.ravel()


def terrain_colours(z: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width, 3) uint8 texture of a height grid ``z (nrow, ncol)`` (m; row = +y,
    col = +x, cell centres = height-field vertices) stretched over the height field: each
    texel coloured by the surface's height under it (blue below the ground level, the median
    height; brown above; full colour at +-2 cm), cell borders darkened when a cell spans 4
    texels or more. Texture row 0 lies at +y, as MuJoCo maps it."""
    nrow, ncol = z.shape
    level = float(np.median(z))
    # texel centres in cell units (texel row 0 at +y, as MuJoCo maps a 2-D texture)
    cu = (np.arange(width) + 0.5) / width * (ncol - 1)
    rv = (height - np.arange(height) - 0.5) / height * (nrow - 1)

    def lerp(values, at, axis):  # linear interpolation of ``values`` along ``axis`` at ``at``
        i = np.clip(np.floor(at).astype(int), 0, values.shape[axis] - 2)
        w = (at - i).astype(np.float32)
        lo, hi = np.take(values, i, axis=axis), np.take(values, i + 1, axis=axis)
        return lo + (hi - lo) * (w[:, None] if axis == 0 else w[None, :])

    zz = lerp(lerp(np.asarray(z, np.float32), cu, axis=1), rv, axis=0)  # bilinear, (height, width)
    t = np.clip((zz - level) / 0.02, -1, 1)  # the surface's own (bilinear) height
    flat = np.array([0.86, 0.84, 0.78], np.float32)
    low, high = np.array([0.2, 0.45, 0.85], np.float32), np.array([0.7, 0.35, 0.12], np.float32)
    rgb = flat + np.abs(t)[..., None] * np.where((t < 0)[..., None], low - flat, high - flat)
    if width / max(ncol - 1, 1) >= 4:  # cell borders (half-way between vertices), one texel wide
        col, row = np.rint(cu).astype(int), np.rint(rv).astype(int)
        edge_c = np.r_[False, col[1:] != col[:-1]]
        edge_r = np.r_[False, row[1:] != row[:-1]]
        rgb *= np.where(edge_r[:, None] | edge_c[None, :], np.float32(0.72), np.float32(1.0))[..., None]
    return np.clip(rgb * 255, 0, 255).astype(np.uint8)


# --- image files ------------------------------------------------------------------------------

def _png_bytes(image) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    (image if isinstance(image, Image.Image) else Image.fromarray(np.asarray(image, np.uint8))).save(buf, format="PNG")
    return buf.getvalue()


def write_png(image: np.ndarray, path: str | os.PathLike) -> Path:
    """Writes an (H, W, 3) uint8 frame as a PNG, atomically; returns the path."""
    path = Path(path)
    runs.atomic_write_bytes(path, _png_bytes(image))
    return path


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def write_grid(frames: Sequence[Sequence[np.ndarray]], path: str | os.PathLike, *,
               title: str | None = None, column_titles: Sequence[str] | None = None,
               row_captions: Sequence[str] | None = None, font_size: int = 15) -> Path:
    """Writes frames ``frames[row][col]`` (all of one size) as one PNG: an optional title on
    top, column titles over the columns and a caption (may hold newlines) over each row."""
    from PIL import Image, ImageDraw

    if not frames or not frames[0]:
        raise RenderError("write_grid needs at least one frame")
    shape = np.asarray(frames[0][0]).shape
    n_cols = max(len(r) for r in frames)
    if any(np.asarray(f).shape != shape for r in frames for f in r):
        raise RenderError(f"all frames of a grid must have one shape, the first is {shape}")
    h, w = shape[:2]
    pad, line = 6, int(font_size * 1.35)
    font, bold = _font(font_size), _font(font_size + 3)
    draw_probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))

    def text_height(text: str, f) -> int:
        return 0 if not text else draw_probe.multiline_textbbox((0, 0), text, font=f, spacing=4)[3] + pad

    width = n_cols * w + (n_cols + 1) * pad

    def wrap(text: str, f) -> str:  # greedy, at spaces, to the canvas width
        lines = []
        for paragraph in text.split("\n"):
            words, current = paragraph.split(" "), ""
            for word in words:
                trial = f"{current} {word}" if current else word
                if current and draw_probe.textlength(trial, font=f) > width - 2 * pad:
                    lines.append(current)
                    current = word
                else:
                    current = trial
            lines.append(current)
        return "\n".join(lines)

    captions = [wrap(c, font) for c in (row_captions or [""] * len(frames))]
    if len(captions) != len(frames):
        raise RenderError(f"{len(frames)} rows but {len(captions)} row captions")
    title = wrap(title, bold) if title else title
    top = text_height(title or "", bold) + (line + pad if column_titles else 0) + pad
    bands = [text_height(c, font) for c in captions]
    height = top + sum(bands) + len(frames) * (h + pad)
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    y = pad
    if title:
        draw.multiline_text((pad, y), title, fill=(0, 0, 0), font=bold, spacing=4)
        y += text_height(title, bold)
    if column_titles:
        for j, name in enumerate(column_titles):
            draw.text((pad + j * (w + pad), y), name, fill=(40, 40, 40), font=font)
        y += line + pad
    y = top
    for row, caption, band in zip(frames, captions, bands):
        if caption:
            draw.multiline_text((pad, y), caption, fill=(0, 0, 0), font=font, spacing=4)
        y += band
        for j, frame in enumerate(row):
            canvas.paste(Image.fromarray(np.asarray(frame, np.uint8)), (pad + j * (w + pad), y))
        y += h + pad
    path = Path(path)
    runs.atomic_write_bytes(path, _png_bytes(canvas))
    return path


def write_gif(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: float = 20.0) -> Path:
    """Writes frames (each (H, W, 3) uint8, one size) as an animated GIF that loops, at
    ``fps`` frames per second (GIF keeps 10 ms steps); returns the path."""
    from PIL import Image

    if len(frames) == 0:
        raise RenderError("write_gif needs at least one frame")
    if not fps > 0:
        raise RenderError(f"fps must be positive, got {fps}")
    if Path(path).suffix.lower() != ".gif":
        raise RenderError(f"animations are written as GIF (no video encoder is a dependency); "
                          f"name the file .gif, got {Path(path).name}")
    images = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
    if any(im.size != images[0].size for im in images):
        raise RenderError("all frames of an animation must have one size")
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(10, int(round(1000 / fps))), loop=0, optimize=False)
    path = Path(path)
    runs.atomic_write_bytes(path, buf.getvalue())
    return path


# --- trajectories -----------------------------------------------------------------------------

def render_trajectory(model: mujoco.MjModel, hfield_data: np.ndarray, qpos: np.ndarray,
                      out_path: str | os.PathLike, *,
                      markers_per_frame: Sequence[Sequence[Marker]] | None = None,
                      fps: float = 20.0, width: int = 480, height: int = 360,
                      distance: float = 0.7, azimuth: float = 120.0, elevation: float = -30.0,
                      shadows: bool = True) -> Path:
    """Renders a motion as an animated GIF; returns ``out_path``.

    model: the scene (any model whose first joint is the trunk's free joint). A model from
        :func:`scene_model` (or compiled from :func:`scene_spec`) shows the terrain coloured by
        height; the physics model of ``foothold.sim.build_model`` renders too, lit only.
    hfield_data: its height field's normalised data (``foothold.sim.hfield_batch(heights)[0]``).
    qpos: (T, nq), one frame per row (subsample a simulation to the frame rate first).
    markers_per_frame: T sequences of :class:`Marker` (e.g. the chosen footholds), or None.
    fps: frames per second of the GIF. Camera: looks at the trunk (qpos[t, :3]) from
        ``distance`` m at ``azimuth`` / ``elevation`` deg, following it.
    shadows: the sun's shadows (False: about twice as fast on a software renderer).
    """
    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq or qpos.shape[0] == 0:
        raise RenderError(f"qpos must be (T, {model.nq}) with T >= 1, got {qpos.shape}")
    if model.njnt == 0 or model.jnt_type[0] != mujoco.mjtJoint.mjJNT_FREE:
        raise RenderError("render_trajectory follows the trunk: the model's first joint must be free")
    if markers_per_frame is not None and len(markers_per_frame) != qpos.shape[0]:
        raise RenderError(f"markers_per_frame has {len(markers_per_frame)} entries for {qpos.shape[0]} frames")
    frames = []
    with SceneRenderer(model, width, height, shadow_radius=0.6 * distance, shadows=shadows) as renderer:
        renderer.set_terrain(hfield_data)
        for t, q in enumerate(qpos):
            camera = Camera(tuple(q[:3]), distance, azimuth, elevation)
            markers = () if markers_per_frame is None else markers_per_frame[t]
            frames.append(renderer.render(q, camera, markers))
    return write_gif(frames, out_path, fps)
