"""A Mitsuba 3 scene for one scan, built once and reused for every view of it.

Kernel compilation is the expensive part of a first render, so a :class:`RenderScene` is built
once per scan (and film resolution); each view only moves the camera and the environment through
``mi.traverse(...)`` + ``update()``, which keeps the compiled kernels (docs/performance.md,
"Render: scaling": per-scan costs amortise over the views).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dataprep.render.cameras import Camera
from dataprep.render.samplers import DEFAULT_SAMPLER, check_sampler
from dataprep.inputs.hdri import Environment
from dataprep.inputs.normals import ShadingNormals, shading_normals
from dataprep.inputs.scan import Scan
from dataprep.variant import mitsuba

# Mitsuba's sensor frame is +x left, +y up, +z forward; ours (OpenCV) is +x right, +y down.
OPENCV_TO_MITSUBA_SENSOR = np.diag([-1.0, -1.0, 1.0, 1.0])


def _albedo_texture(mi, scan: Scan) -> dict:
    if scan.texture is not None and scan.uv is not None:
        texture = np.ascontiguousarray(scan.texture, np.float32)
        # raw=True: the array is already linear albedo; Mitsuba must not decode it as sRGB again.
        spec = {"type": "bitmap", "raw": True, "filter_type": "bilinear", "wrap_mode": "repeat"}
        if min(texture.shape[:2]) < 2:
            # Only a Bitmap gets Mitsuba's up-sampling of textures under 2x2 texels.
            return {**spec, "bitmap": mi.Bitmap(texture)}
        # As a tensor, not a Bitmap: measured on Mitsuba 3.9.1 (llvm), mi.TensorXf maps the
        # float32 array without copying it, so the plugin's input is the scan's own buffer; a
        # Bitmap was copied twice more (setting up an 8192^2 texture: 2.7 GB peak -> 1.1 GB; the
        # same texels, so the same renders). Dr.Jit's texture still makes its own copy, padded to
        # RGBA float32 (16 bytes a texel), at the first render.
        return {**spec, "data": mi.TensorXf(texture)}
    if scan.vertex_colors is not None:
        return {"type": "mesh_attribute", "name": "vertex_color"}
    raise ValueError(f"scan {scan.scan_id} has no albedo")


def build_mesh(mi, scan: Scan, normals: ShadingNormals | None = None):
    """The scan as a Mitsuba mesh built from arrays (no file loader, so no hidden v-flip), its
    vertices split at creases for its shading normals (``normals``: ``shading_normals`` of this
    scan, computed here when not given; dataprep/inputs/normals.py)."""
    if normals is None:
        normals = shading_normals(scan.vertices, scan.faces)
    scan = normals.split(scan)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": _albedo_texture(mi, scan)})
    has_uv = scan.uv is not None
    mesh = mi.Mesh(scan.scan_id, len(scan.vertices), len(scan.faces), props,
                   has_vertex_normals=True, has_vertex_texcoords=has_uv)
    params = mi.traverse(mesh)
    # The mesh's own arrays only: an update() of the BSDF's texture parameter evaluates the
    # texture's unpadded tensor(), a second float32 copy beside its padded one (8192^2: +0.8 GB).
    params.keep(["vertex_positions", "faces", "vertex_normals", "vertex_texcoords"])
    params["vertex_positions"] = mi.Float(np.asarray(scan.vertices, np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(scan.faces, np.uint32).ravel())
    params["vertex_normals"] = mi.Float(normals.normals.astype(np.float32).ravel())
    if has_uv:
        # Mitsuba's texture lookups put v = 0 at the image's top row; ours (OBJ) at the bottom.
        uv = np.column_stack([scan.uv[:, 0], 1.0 - scan.uv[:, 1]])
        params["vertex_texcoords"] = mi.Float(uv.astype(np.float32).ravel())
    if scan.vertex_colors is not None:
        mesh.add_attribute("vertex_color", 3, mi.Float(np.asarray(scan.vertex_colors, np.float32).ravel()))
    params.update()
    return mesh


def bounding_sphere(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre of the bounding box and the radius of the sphere around it that holds every vertex."""
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    return centre, float(np.linalg.norm(vertices - centre, axis=1).max())


def _opaque_transform(mi, matrix: np.ndarray):
    """A Transform4f whose entries are opaque JIT variables (no literal-baked recompiles)."""
    import drjit as dr

    transform = mi.Transform4f(np.asarray(matrix, np.float64).tolist())
    dr.make_opaque(transform)
    return transform


@dataclass
class RenderScene:
    """A loaded scene plus the handles needed to move its camera and environment."""

    mi_scene: object
    params: object             # mi.SceneParameters
    camera_model: str
    width: int
    height: int
    centre: np.ndarray         # bounding sphere of the scan, world units
    radius: float
    has_environment: bool
    environment_id: str | None = None
    sampler: str = "independent"  # the shaded RGB's Mitsuba sampler (dataprep.render.samplers)
    environment_rotation_deg: float = 0.0
    environment_scale: float = 1.0

    def set_camera(self, camera: Camera) -> None:
        if (camera.model, camera.width, camera.height) != (self.camera_model, self.width, self.height):
            raise ValueError(f"scene was built for a {self.width}x{self.height} {self.camera_model} camera, "
                             f"got {camera.width}x{camera.height} {camera.model}; build a new scene")
        mi = mitsuba()
        import drjit as dr

        # Every per-view value goes in as an opaque JIT variable: a Python float would be baked
        # into the kernel as a literal and force a recompile (~0.3 s) for each new view.
        opaque = lambda value: dr.opaque(mi.Float, float(value))  # noqa: E731
        pose = camera.cam_to_world @ OPENCV_TO_MITSUBA_SENSOR
        if camera.model == "perspective":
            self.params["sensor.x_fov"] = opaque(np.degrees(2 * np.arctan((camera.width / 2) / camera.K[0, 0])))
            for axis, size, c in (("x", camera.width, camera.K[0, 2]), ("y", camera.height, camera.K[1, 2])):
                # Mitsuba's offset is a fraction of the film size from the film centre, measured along
                # its own sensor axes, which point the other way (x left, y up) from ours.
                self.params[f"sensor.principal_point_offset_{axis}"] = opaque(-(c - (size - 1) / 2) / size)
        else:
            # Mitsuba's orthographic film spans [-1, 1] in camera x (aspect-corrected in y): scale it
            # so that one pixel is 1 / fx scene units, as our K says.
            pose = pose @ np.diag([camera.width / (2 * camera.K[0, 0]), camera.width / (2 * camera.K[0, 0]), 1, 1])
        self.params["sensor.to_world"] = _opaque_transform(mi, pose)
        self.params.update()

    def set_environment_map(self, environment: Environment) -> None:
        """Swap the HDRI of this scene (same scan, same kernels) for another one."""
        if not self.has_environment:
            raise ValueError("scene was built without an environment map")
        if self.environment_id == environment.hdri_id:
            return
        mi = mitsuba()
        radiance = np.asarray(environment.radiance, np.float32)
        # Mitsuba's envmap keeps one wrapped column on each side of the image (measured on 3.9.1:
        # data is H x (W + 2) with columns [W-1, 0 .. W-1, 0]); a new map must come the same way.
        padded = np.concatenate([radiance[:, -1:], radiance, radiance[:, :1]], axis=1)
        self.params["env.data"] = mi.TensorXf(np.ascontiguousarray(padded))
        self.params.update()
        self.environment_id = environment.hdri_id

    def set_environment(self, rotation_deg: float, scale: float) -> None:
        """Rotate the environment about world +Y and set its radiance multiplier."""
        if not self.has_environment:
            raise ValueError("scene has no environment map")
        mi = mitsuba()
        import drjit as dr

        c, s = np.cos(np.radians(rotation_deg)), np.sin(np.radians(rotation_deg))
        rotation = np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])  # about +Y
        self.params["env.to_world"] = _opaque_transform(mi, rotation)
        self.params["env.scale"] = dr.opaque(mi.Float, float(scale))
        self.params.update()
        self.environment_rotation_deg, self.environment_scale = float(rotation_deg), float(scale)


def build_scene(scan: Scan, camera: Camera, environment: Environment | None = None, *,
                max_depth: int = 8, constant_radiance: float | None = None, sampler: str | None = None,
                normals: ShadingNormals | None = None) -> RenderScene:
    """One scan, one camera model/resolution, and either an HDRI or a constant environment;
    ``sampler`` is the shaded RGB's (dataprep.render.samplers; default DEFAULT_SAMPLER);
    ``normals`` the scan's ``shading_normals`` when already computed (see ``build_mesh``)."""

    sampler = sampler or DEFAULT_SAMPLER
    check_sampler(sampler)
    mi = mitsuba()
    import drjit as dr

    # A worker drops its previous scan's scene before building the next one; Dr.Jit keeps that
    # scene's buffers in its allocation cache, which the new scene's differently sized ones do not
    # reuse (measured under a 16384x8192 HDRI: a second scene peaked at 16.1 GB, 11.9 after a flush).
    dr.flush_malloc_cache()
    film = {"type": "hdrfilm", "width": camera.width, "height": camera.height, "pixel_format": "rgba",
            # Box filter: each sample lands in its own pixel only, so alpha is the covered fraction.
            "rfilter": {"type": "box"}}
    sensor = {"type": camera.model, "film": film, "sampler": {"type": sampler}}
    if camera.model == "perspective":
        sensor["fov_axis"] = "x"
        sensor["fov"] = 45.0  # replaced by set_camera
    scene = {"type": "scene", "scan": build_mesh(mi, scan, normals), "sensor": sensor,
             # hide_emitters: camera rays that miss return 0 radiance and 0 alpha (masked background).
             "integrator": {"type": "path", "max_depth": max_depth, "hide_emitters": True}}
    if environment is not None:
        scene["env"] = {"type": "envmap", "bitmap": mi.Bitmap(environment.radiance), "scale": 1.0}
    elif constant_radiance is not None:
        scene["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": float(constant_radiance)}}
    centre, radius = bounding_sphere(np.asarray(scan.vertices, np.float64))
    rs = RenderScene(mi.load_dict(scene), None, camera.model, camera.width, camera.height, centre, radius,
                     has_environment=environment is not None,
                     environment_id=environment.hdri_id if environment is not None else None, sampler=sampler)
    rs.params = mi.traverse(rs.mi_scene)
    # Only what set_camera / set_environment* change: with the texture's parameter among them,
    # their update() evaluated its unpadded tensor(), a second float32 copy of the texture
    # (measured on Mitsuba 3.9.1 llvm, 8192^2: +0.8 GB); the renders are the same without it.
    rs.params.keep([key for key in rs.params.keys() if key.startswith(("sensor.", "env."))])
    # The texture plugin's set-up temporaries (an 8192^2 texture: 0.27 GB) stay in Dr.Jit's
    # allocation cache otherwise, beside the texture's padded copy that the first render makes.
    dr.flush_malloc_cache()
    rs.set_camera(camera)
    return rs
