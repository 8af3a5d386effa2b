"""Render one job with Blender Cycles (CPU) and time it; the peer side of benchmarks/peers.py.

    .venv-blender/bin/python benchmarks/cycles_render.py JOB.json     # set up by scripts/setup_blender.sh

Runs under Blender's own Python (bpy), so it imports nothing of this project. The job (written by
peers.py) is in our conventions: world +Y up, camera cam_to_world in OpenCV axes, uv with v = 0 at
the texture's bottom row, texture and HDRI as float32 .npy arrays (top row first, linear). Arrays
rather than OBJ/HDR files so that nothing is re-quantised, v-flipped, merged or colour-converted
on the way in. Writes one multilayer float EXR per render (combined RGBA premultiplied, plus the
normal / depth / diffuse-colour passes when asked) and prints timings as JSON on stdout.
"""
import json
import sys
import time
from pathlib import Path

start = time.perf_counter()
import bpy  # noqa: E402
import numpy as np  # noqa: E402
from mathutils import Matrix  # noqa: E402

IMPORT_SECONDS = time.perf_counter() - start

# Ours is +Y up, Blender +Z up: world (x, y, z) -> Blender (x, -z, y), a proper rotation, applied to
# the mesh, the camera and (through the image roll and mapping below) the environment alike.
Y_UP_TO_Z_UP = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
# OpenCV camera axes (x right, y down, z forward) -> Blender's (x right, y up, looking down -z).
OPENCV_TO_BLENDER_CAMERA = np.diag([1.0, -1.0, -1.0])


def float_image(name: str, rgb: np.ndarray):
    """A float image holding these exact linear values (Blender stores rows bottom first)."""
    h, w = rgb.shape[:2]
    image = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    # Non-Color: the values are used as they are; a float buffer is never sRGB-decoded, and this
    # also rules out a scene-linear -> working-space conversion.
    image.colorspace_settings.name = "Non-Color"
    rgba = np.concatenate([rgb[::-1], np.ones((h, w, 1), np.float32)], axis=2)
    image.pixels.foreach_set(np.ascontiguousarray(rgba, np.float32).ravel())
    image.update()
    return image


def build_mesh(job: dict):
    data = np.load(job["mesh"])
    vertices = data["vertices"] @ Y_UP_TO_Z_UP.T
    faces = data["faces"].astype(np.int64)
    mesh = bpy.data.meshes.new("scan")
    mesh.from_pydata(vertices.tolist(), [], faces.tolist())
    mesh.shade_smooth()
    # Our renderer's shading normals (crease-aware, computed in numpy), so shading matches.
    mesh.normals_split_custom_set_from_vertices((data["normals"] @ Y_UP_TO_Z_UP.T).tolist())
    corner_vertex = faces.ravel()  # from_pydata keeps face and corner order
    material = bpy.data.materials.new("albedo")
    material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    nodes.clear()
    # Diffuse BSDF (roughness 0: Lambertian) is Mitsuba's `diffuse`; Principled adds a specular lobe.
    bsdf = nodes.new("ShaderNodeBsdfDiffuse")
    links.new(bsdf.outputs["BSDF"], nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    if job.get("texture"):
        uv_layer = mesh.uv_layers.new(name="uv")
        uv_layer.data.foreach_set("uv", data["uv"][corner_vertex].astype(np.float32).ravel())  # v=0 bottom, as ours
        texture = nodes.new("ShaderNodeTexImage")
        texture.image = float_image("albedo", np.load(job["texture"]))
        texture.interpolation, texture.extension = "Linear", "REPEAT"  # Mitsuba: bilinear, repeat
        links.new(texture.outputs["Color"], bsdf.inputs["Color"])
    else:
        colours = mesh.color_attributes.new("albedo", "FLOAT_COLOR", "POINT")
        rgba = np.concatenate([data["vertex_colors"], np.ones((len(vertices), 1))], axis=1)
        colours.data.foreach_set("color", rgba.astype(np.float32).ravel())
        attribute = nodes.new("ShaderNodeVertexColor")
        attribute.layer_name = "albedo"
        links.new(attribute.outputs["Color"], bsdf.inputs["Color"])
    mesh.materials.append(material)
    obj = bpy.data.objects.new("scan", mesh)
    bpy.context.scene.collection.objects.link(obj)


def build_world(job: dict):
    world = bpy.data.worlds.new("environment")
    bpy.context.scene.world = world
    world.use_nodes = True
    nodes, links = world.node_tree.nodes, world.node_tree.links
    nodes.clear()
    background = nodes.new("ShaderNodeBackground")
    links.new(background.outputs["Background"], nodes.new("ShaderNodeOutputWorld").inputs["Surface"])
    if job.get("hdri") is None:  # constant environment (furnace check)
        background.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
        background.inputs["Strength"].default_value = float(job["constant_radiance"])
        return
    radiance = np.load(job["hdri"])
    # Mitsuba's envmap has the image's centre column at world +Z, Cycles' (after Y_UP_TO_Z_UP) at our
    # +X, a quarter turn apart: rolling the image by W/4 columns lines them up without resampling
    # (checked by peers.py --check with a directional HDRI).
    environment = nodes.new("ShaderNodeTexEnvironment")
    environment.image = float_image("hdri", np.roll(radiance, radiance.shape[1] // 4, axis=1))
    environment.interpolation = "Linear"
    # World importance sampling stays at Cycles' default (what BlenderProc users get). Measured on bpy
    # 5.0.1: it makes a flat white map 0.7% brighter than sampling_method NONE or a constant colour.
    # Our rotation about world +Y is a rotation about Blender +Z; the texture is looked up at the
    # inversely rotated direction.
    mapping = nodes.new("ShaderNodeMapping")
    mapping.vector_type = "POINT"
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, -np.radians(job["hdri_rotation_deg"]))
    links.new(nodes.new("ShaderNodeTexCoord").outputs["Generated"], mapping.inputs["Vector"])
    links.new(mapping.outputs["Vector"], environment.inputs["Vector"])
    links.new(environment.outputs["Color"], background.inputs["Color"])
    background.inputs["Strength"].default_value = float(job["hdri_scale"])


def build_camera(job: dict):
    size = int(job["resolution"])
    camera = bpy.data.cameras.new("camera")
    camera.sensor_fit = "HORIZONTAL"
    camera.angle = np.radians(job["fov_x_deg"])
    # Principal point offset from the image centre, in units of the image width (Blender's shift).
    cx, cy = job["principal_point"]
    camera.shift_x, camera.shift_y = -(cx - (size - 1) / 2) / size, (cy - (size - 1) / 2) / size
    camera.clip_start, camera.clip_end = 1e-3, 1e4
    pose = np.array(job["cam_to_world"], np.float64)
    matrix = np.eye(4)
    matrix[:3, :3] = Y_UP_TO_Z_UP @ pose[:3, :3] @ OPENCV_TO_BLENDER_CAMERA
    matrix[:3, 3] = Y_UP_TO_Z_UP @ pose[:3, 3]
    obj = bpy.data.objects.new("camera", camera)
    obj.matrix_world = Matrix(matrix.tolist())
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.scene.camera = obj


def configure(job: dict):
    scene = bpy.context.scene
    render, cycles = scene.render, scene.cycles
    render.engine = "CYCLES"
    cycles.device = "CPU"
    render.threads_mode, render.threads = "FIXED", int(job["threads"])
    render.resolution_x = render.resolution_y = int(job["resolution"])
    render.resolution_percentage = 100
    render.film_transparent = True           # background masked out, alpha = coverage, like ours
    cycles.samples = int(job["spp"])
    # Without "adaptive_threshold" every pixel gets exactly spp samples, as ours; with it, Cycles
    # stops sampling a pixel once its noise estimate is below the threshold (spp is the maximum).
    cycles.use_adaptive_sampling = bool(job.get("adaptive_threshold"))
    if cycles.use_adaptive_sampling:
        cycles.adaptive_threshold, cycles.adaptive_min_samples = float(job["adaptive_threshold"]), 0  # 0: Cycles' own
    # "denoise": Cycles' own OIDN (what BlenderProc turns on), with its albedo and normal passes,
    # prefiltered (ACCURATE) because they come from the same noisy samples; CPU, quality HIGH.
    cycles.use_denoising = bool(job.get("denoise"))
    if cycles.use_denoising:
        cycles.denoiser, cycles.denoising_input_passes = "OPENIMAGEDENOISE", "RGB_ALBEDO_NORMAL"
        cycles.denoising_prefilter, cycles.denoising_quality, cycles.denoising_use_gpu = "ACCURATE", "HIGH", False
    cycles.pixel_filter_type, cycles.filter_width = "BOX", 1.0  # ours: box filter, one pixel
    # Defaults that would bias the comparison: clamp indirect at 10, 4 diffuse bounces, light cut-off.
    cycles.sample_clamp_direct = cycles.sample_clamp_indirect = 0.0
    cycles.light_sampling_threshold = 0.0
    # Mitsuba's max_depth counts path vertices (2 = direct light only), Cycles' bounces count
    # indirect ones (0 = direct light only): max_depth 8 is 6 bounces.
    bounces = int(job["max_depth"]) - 2
    cycles.max_bounces = cycles.diffuse_bounces = cycles.glossy_bounces = bounces
    cycles.transmission_bounces = cycles.transparent_max_bounces = bounces
    # Keep the synced scene and BVH between renders: Cycles' best case for many views of one scan.
    render.use_persistent_data = bool(job.get("persistent_data", True))
    scene.view_settings.view_transform, scene.view_settings.look = "Standard", "None"
    scene.view_settings.exposure, scene.view_settings.gamma = 0.0, 1.0
    settings = render.image_settings
    settings.media_type = "MULTI_LAYER_IMAGE"  # bpy 5.x: multilayer EXR is a media type, not a file format
    settings.file_format, settings.color_depth, settings.exr_codec = "OPEN_EXR_MULTILAYER", "32", "NONE"
    layer = scene.view_layers[0]
    for name in ("use_pass_normal", "use_pass_z", "use_pass_diffuse_color"):
        setattr(layer, name, bool(job.get("passes")))


def main() -> None:
    job = json.loads(Path(sys.argv[1]).read_text())
    start = time.perf_counter()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    configure(job)
    build_mesh(job)
    build_world(job)
    build_camera(job)
    setup_seconds = time.perf_counter() - start
    out = Path(job["output"])
    out.mkdir(parents=True, exist_ok=True)
    seconds, files = [], []
    for k, seed in enumerate(job["seeds"]):
        bpy.context.scene.cycles.seed = int(seed)
        files.append(str(out / f"render_{k:02d}.exr"))
        bpy.context.scene.render.filepath = files[-1]
        # write_still writes every pass (Blender 5: one EXR part per pass). The write, ~12 MB
        # uncompressed at 512x512 with passes, is inside the timing.
        start = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        seconds.append(time.perf_counter() - start)
    print(json.dumps({
        "blender": bpy.app.version_string, "import_s": IMPORT_SECONDS, "setup_s": setup_seconds,
        "first_render_s": seconds[0], "median_later_render_s": float(np.median(seconds[1:])) if seconds[1:] else None,
        "render_s": seconds, "files": files, "threads": bpy.context.scene.render.threads,
        "view_transform": bpy.context.scene.view_settings.view_transform,
        "persistent_data": bpy.context.scene.render.use_persistent_data,
    }))


if __name__ == "__main__":
    main()
