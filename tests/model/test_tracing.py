"""model.tracing against closed forms: ray-sphere roots for front/back depths and normals,
finite differences of the closed-form depth for the implicit (IDR) gradient, a dense 1-D search
along each ray for non-metric SDFs and for the fallback of rays that never converge."""
import math

import numpy as np
import pytest
import torch

from model.tracing import (implicit_points, normals_at, patch_uv, pixel_rays, random_patch,
                           sphere_trace, trace_front_and_back)

SIZE, FOCAL = 32, 40.0


def intrinsics(batch=1, dtype=torch.float32):
    centre = (SIZE - 1) / 2
    K = torch.tensor([[FOCAL, 0.0, centre], [0.0, FOCAL, centre], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(batch, 3, 3).clone()


def all_pixels(batch=1, dtype=torch.float32):
    rows, cols = torch.meshgrid(torch.arange(SIZE), torch.arange(SIZE), indexing="ij")
    return patch_uv(rows, cols, dtype).expand(batch, -1, -1).clone()


def spheres_sdf(centres, radii):
    """Union of spheres, one set per example: centres (B, S, 3), radii (B, S)."""
    def sdf(points):                                              # (B, R, 3) -> (B, R)
        distances = (points[:, :, None, :] - centres[:, None]).norm(dim=-1) - radii[:, None]
        return distances.min(dim=-1).values
    return sdf


def ray_spheres(directions, centres, radii):
    """Closed-form nearest and farthest crossing t of camera rays (origin 0, unit directions)
    with a union of spheres, and the largest discriminant (> 0: the line hits), numpy float64."""
    v = np.asarray(directions, np.float64)[..., None, :]          # (B, R, 1, 3)
    c = np.asarray(centres, np.float64)[:, None]                  # (B, 1, S, 3)
    b = (v * c).sum(-1)                                           # (B, R, S)
    disc = b * b - ((c * c).sum(-1) - np.asarray(radii, np.float64)[:, None] ** 2)
    root = np.sqrt(np.where(disc > 0, disc, np.nan))
    near = np.where(np.isnan(root), np.inf, b - root).min(-1)
    far = np.where(np.isnan(root), -np.inf, b + root).max(-1)
    return near, far, disc.max(-1)


# --------------------------------------------------------------------------- camera rays

def test_pixel_rays_reproject_to_their_pixels():
    K = torch.tensor([[[40.0, 0.0, 12.3], [0.0, 44.0, 17.9], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    uv = torch.rand(1, 50, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 32
    v = pixel_rays(K, uv)
    assert torch.allclose(v.norm(dim=-1), torch.ones(1, 50, dtype=torch.float64))
    assert (v[..., 2] > 0).all()
    projected = (v / v[..., 2:]) @ K[0].T
    assert torch.allclose(projected[..., :2], uv, atol=1e-10)
    centre = pixel_rays(K, torch.tensor([[[12.3, 17.9]]], dtype=torch.float64))
    assert torch.allclose(centre, torch.tensor([[[0.0, 0.0, 1.0]]], dtype=torch.float64))


def test_random_patch_is_a_window_inside_the_image_and_reproducible():
    seen, generator = set(), torch.Generator().manual_seed(0)
    for _ in range(3000):                                          # 13 x 23 possible windows
        rows, cols = random_patch(20, 30, 8, generator)
        assert rows.shape == cols.shape == (8, 8)
        assert rows.min() >= 0 and rows.max() <= 19 and cols.min() >= 0 and cols.max() <= 29
        assert (rows[:, 0] == rows[0, 0] + torch.arange(8)).all() and (rows == rows[:, :1]).all()
        assert (cols[0] == cols[0, 0] + torch.arange(8)).all() and (cols == cols[:1]).all()
        seen.add((int(rows[0, 0]), int(cols[0, 0])))
    assert (0, 0) in seen and (12, 22) in seen                    # both extreme corners occur
    again = random_patch(20, 30, 8, torch.Generator().manual_seed(7))
    assert all(torch.equal(a, b) for a, b in zip(again, random_patch(20, 30, 8, torch.Generator().manual_seed(7))))
    uv = patch_uv(*again)
    assert uv.shape == (64, 2) and uv[1].tolist() == [float(again[1][0, 1]), float(again[0][0, 1])]
    with pytest.raises(ValueError):
        random_patch(16, 16, 32)


# --------------------------------------------------------------------------- front and back hits

# Example 0: a sphere on the optical axis; example 1: an off-axis one (per-example z bounds).
CENTRES = torch.tensor([[[0.0, 0.0, 2.5]], [[0.3, -0.2, 2.6]]])
RADII = torch.tensor([[0.4], [0.3]])
Z_NEAR, Z_FAR = torch.tensor([1.9, 2.1]), torch.tensor([3.1, 3.1])
MARGIN = 1e-3                     # |discriminant| below this: grazing, neither hit nor miss asserted


def check_against_closed_form(result, centres, radii, z_near, z_far, tolerance=1e-4):
    """Hits inside the silhouette at the closed-form depths, misses outside (t = t_end, or the
    closest visited sample for the few misses that run out of steps, between the bounds);
    returns the converged fractions of the rays whose line clearly hits."""
    near, far, disc = ray_spheres(result.directions, centres, radii)
    v_z = result.directions[..., 2].double().numpy()
    inside, outside = disc > MARGIN, disc < -MARGIN
    front, back = result.hit_front.numpy(), result.hit_back.numpy()
    assert not front[outside].any() and not back[outside].any()
    depth_front = result.t_front.double().numpy() * v_z
    depth_back = result.t_back.double().numpy() * v_z
    assert np.abs(depth_front - near * v_z)[front & inside].max() < tolerance
    assert np.abs(depth_back - far * v_z)[back & inside].max() < tolerance
    zn = np.broadcast_to(np.asarray(z_near, np.float64).reshape(-1, 1), v_z.shape)
    zf = np.broadcast_to(np.asarray(z_far, np.float64).reshape(-1, 1), v_z.shape)
    within = lambda depth: (depth >= zn - 1e-5) & (depth <= zf + 1e-5)
    assert within(depth_front)[outside].all() and within(depth_back)[outside].all()
    ended = np.isclose(depth_front, zf, atol=1e-5) & np.isclose(depth_back, zn, atol=1e-5)
    return front[inside].mean(), back[inside].mean(), ended[outside].mean()


def test_front_and_back_depths_match_ray_sphere_roots():
    result = trace_front_and_back(spheres_sdf(CENTRES, RADII), intrinsics(2), all_pixels(2),
                                  Z_NEAR, Z_FAR, steps=64, epsilon=1e-5)
    assert result.t_front.dtype == torch.float32 and result.hit_front.dtype == torch.bool
    assert check_against_closed_form(result, CENTRES, RADII, Z_NEAR, Z_FAR) == (1.0, 1.0, 1.0)


def test_normals_at_hits_are_the_sphere_normals():
    sdf = spheres_sdf(CENTRES, RADII)
    result = trace_front_and_back(sdf, intrinsics(2), all_pixels(2), Z_NEAR, Z_FAR, steps=64, epsilon=1e-5)
    camera = torch.zeros_like(result.directions)
    for t, hit, facing in ((result.t_front, result.hit_front, -1), (result.t_back, result.hit_back, 1)):
        points = implicit_points(sdf, camera, result.directions, t)
        normals = normals_at(sdf, points)
        expected = (points - CENTRES) / RADII[..., None]
        assert hit.sum() > 100
        assert (normals - expected)[hit].norm(dim=-1).max() < 1e-4
        # front normals face the camera, back normals point away from it (not flipped)
        assert (facing * (normals * result.directions).sum(-1)[hit] > 0).all()


def test_two_spheres_front_hits_the_near_one_back_the_far_ones_back():
    centres = torch.tensor([[[0.0, 0.0, 2.2], [0.0, 0.0, 2.9]]])
    radii = torch.tensor([[0.2, 0.35]])
    result = trace_front_and_back(spheres_sdf(centres, radii), intrinsics(), all_pixels(),
                                  1.8, 3.4, steps=64, epsilon=1e-5)
    assert check_against_closed_form(result, centres, radii, 1.8, 3.4) == (1.0, 1.0, 1.0)
    middle = SIZE // 2 * SIZE + SIZE // 2                          # a pixel next to the axis
    depth_front = float(result.t_front[0, middle] * result.directions[0, middle, 2])
    depth_back = float(result.t_back[0, middle] * result.directions[0, middle, 2])
    assert 2.0 < depth_front < 2.01 and 3.24 < depth_back < 3.25    # near sphere / far sphere's back


def test_float64_and_autocast():
    sdf = spheres_sdf(CENTRES.double(), RADII.double())
    result = trace_front_and_back(sdf, intrinsics(2, torch.float64), all_pixels(2, torch.float64),
                                  Z_NEAR, Z_FAR, steps=64, epsilon=1e-9)
    assert result.t_front.dtype == torch.float64
    check_against_closed_form(result, CENTRES, RADII, Z_NEAR, Z_FAR, tolerance=1e-7)

    torch.manual_seed(0)
    mlp = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Softplus(), torch.nn.Linear(16, 1))
    mlp_sdf = lambda p: spheres_sdf(CENTRES, RADII)(p) + 0.01 * mlp(p)[..., 0]
    plain = trace_front_and_back(mlp_sdf, intrinsics(2), all_pixels(2), Z_NEAR, Z_FAR, 32, 1e-4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert mlp(torch.zeros(1, 3)).dtype == torch.bfloat16        # autocast is really on
        mixed = trace_front_and_back(mlp_sdf, intrinsics(2), all_pixels(2), Z_NEAR, Z_FAR, 32, 1e-4)
        points = implicit_points(mlp_sdf, torch.zeros_like(mixed.directions), mixed.directions, mixed.t_front)
        normals = normals_at(mlp_sdf, points)
    assert mixed.t_front.dtype == points.dtype == normals.dtype == torch.float32
    assert torch.equal(plain.t_front, mixed.t_front) and torch.equal(plain.t_back, mixed.t_back)


# --------------------------------------------------------------------------- SDFs that are not distances

def scaled_sdf(scale):
    sphere = spheres_sdf(CENTRES, RADII)
    return lambda points: scale * sphere(points)


@pytest.mark.parametrize("options, least", [({}, 0.45), ({"march_samples": 64}, 1.0), ({"max_step": 0.05}, 1.0),
                                             ({"step_scale": 0.5}, 0.99)])
def test_overshooting_sdf_converges_through_sign_changes(options, least, capsys):
    """3 (|p - c| - r) steps three times too far: every step towards the sphere lands inside,
    and the sign change is refined to the exact crossing. A step from far off can also clear
    the whole thin chord near the silhouette (then no sign change is seen): plain tracing
    misses those rays, each option recovers them."""
    result = trace_front_and_back(scaled_sdf(3.0), intrinsics(2), all_pixels(2), Z_NEAR, Z_FAR,
                                  steps=32, epsilon=1e-5, **options)
    front, back, _ = check_against_closed_form(result, CENTRES, RADII, Z_NEAR, Z_FAR)
    with capsys.disabled():
        print(f"\n3x SDF {options}: converged front {front:.3f} back {back:.3f}")
    assert min(front, back) >= least


def test_under_scaled_sdf_hits_are_polished_by_secant_steps(capsys):
    """0.3 (|p - c| - r) (|grad f| < 1, like a geometric initialisation): |d| < epsilon = 1e-3
    leaves the samples up to ~epsilon / 0.3 short of the surface; the secant polish (default)
    removes that. step_scale 2 (over-relaxation) reaches the surface in the 32 steps."""
    errors = {}
    for polish_steps in (0, 2):
        result = trace_front_and_back(scaled_sdf(0.3), intrinsics(2), all_pixels(2), Z_NEAR, Z_FAR, steps=32,
                                      epsilon=1e-3, step_scale=2.0, polish_steps=polish_steps)
        near, far, disc = ray_spheres(result.directions, CENTRES, RADII)
        v_z = result.directions[..., 2].double().numpy()
        inside = disc > MARGIN
        assert result.hit_front.numpy()[inside].all() and result.hit_back.numpy()[inside].all()
        errors[polish_steps] = np.concatenate([np.abs(result.t_front.double().numpy() - near)[inside] * v_z[inside],
                                               np.abs(result.t_back.double().numpy() - far)[inside] * v_z[inside]])
    with capsys.disabled():
        print(f"\nunder-scaled SDF depth error median/max: no polish {np.median(errors[0]):.1e}/{errors[0].max():.1e}"
              f", polished {np.median(errors[2]):.1e}/{errors[2].max():.1e}")
    assert np.median(errors[0]) > 1e-3
    assert np.median(errors[2]) < 1e-5 and errors[2].max() < 1e-3


def wavy_sdf(points):
    """|p - c| - r plus a ripple: |grad| up to ~1.9, not a distance; its zero set is not a sphere."""
    sphere = spheres_sdf(CENTRES.to(points.dtype), RADII.to(points.dtype))(points)
    x, y, z = (25.0 * points).unbind(-1)
    return sphere + 0.02 * torch.sin(x) * torch.sin(y) * torch.sin(z)


def first_crossing(sdf, directions, t_start, t_end, samples=4000):
    """Oracle: the first sign change of sdf on a dense uniform grid (spacing ~3e-4, far below
    the ripple's period), bisected in float64."""
    directions = directions.double()
    fractions = torch.linspace(0, 1, samples, dtype=torch.float64)
    ts = t_start[..., None] + fractions * (t_end - t_start)[..., None]           # (B, R, n)
    d = sdf((ts[..., None] * directions[..., None, :]).flatten(1, 2)).reshape(ts.shape)
    change = d[..., :-1] * d[..., 1:] <= 0
    first = change.to(torch.uint8).argmax(-1, keepdim=True)
    lo, hi = ts.gather(-1, first)[..., 0], ts.gather(-1, first + 1)[..., 0]
    lo_d = d.gather(-1, first)[..., 0]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        mid_d = sdf(mid[..., None] * directions)
        same = mid_d * lo_d > 0
        lo, lo_d, hi = torch.where(same, mid, lo), torch.where(same, mid_d, lo_d), torch.where(same, hi, mid)
    return change.any(-1), 0.5 * (lo + hi)


@pytest.mark.parametrize("options", [{}, {"march_samples": 64}])
def test_wavy_sdf_front_and_back_match_a_dense_search(options, capsys):
    result = trace_front_and_back(wavy_sdf, intrinsics(2), all_pixels(2), Z_NEAR, Z_FAR,
                                  steps=48, epsilon=1e-5, **options)
    v = result.directions.double()
    t_near, t_far = Z_NEAR[:, None] / v[..., 2], Z_FAR[:, None] / v[..., 2]
    front_exists, t_front = first_crossing(wavy_sdf, v, t_near, t_far)
    back_exists, t_back = first_crossing(wavy_sdf, v, t_far, t_near)   # from the far side
    fractions = []
    for exists, t_true, t, hit in ((front_exists, t_front, result.t_front, result.hit_front),
                                   (back_exists, t_back, result.t_back, result.hit_back)):
        error = (t.double() - t_true).abs() * v[..., 2]
        # every reported hit is a zero of f; nearly all are the first crossing itself
        points = t.double()[..., None] * v
        assert wavy_sdf(points)[hit].abs().max() < 1e-4
        assert not (hit & ~exists).any()
        correct = hit & exists & (error < 1e-4)
        fractions.append(correct.sum().item() / exists.sum().item())
    with capsys.disabled():
        print(f"\nwavy SDF {options}: first crossing found front {fractions[0]:.3f} back {fractions[1]:.3f}")
    assert min(fractions) > (0.99 if options else 0.9)


# --------------------------------------------------------------------------- fallback of unconverged rays

def test_grazing_miss_returns_the_closest_visited_sample():
    """A ray passing 2 mm outside the sphere: |d| never drops below epsilon, the steps run out
    near the closest approach, and t is the visited sample of smallest |d|."""
    centre, radius, gap, steps = 2.5, 0.4, 2e-3, 40
    angle = math.asin((radius + gap) / centre)
    direction = torch.tensor([[[math.sin(angle), 0.0, math.cos(angle)]]], dtype=torch.float64)
    sdf = spheres_sdf(torch.tensor([[[0.0, 0.0, centre]]], dtype=torch.float64),
                      torch.tensor([[radius]], dtype=torch.float64))
    t, converged = sphere_trace(sdf, torch.zeros_like(direction), direction, 1.5, 3.5, steps, 1e-3)
    assert not converged.item() and t.item() < 3.5

    def distance(s):                                                   # plain closed form
        x, z = s * math.sin(angle), s * math.cos(angle)
        return math.hypot(x, z - centre) - radius

    visited, s = [], 1.5                                               # independent scalar tracer
    for _ in range(steps):
        visited.append((abs(distance(s)), s))
        s += abs(distance(s))
    assert t.item() == pytest.approx(min(visited)[1], abs=1e-12)
    grid = np.linspace(1.5, 3.5, 2_000_001)                            # dense 1-D search
    abs_d = np.abs(np.hypot(grid * math.sin(angle), grid * math.cos(angle) - centre) - radius)
    assert abs(t.item() - grid[abs_d.argmin()]) < 2 * gap
    assert abs(distance(t.item())) - abs_d.min() < 1e-5


def test_rays_starting_past_their_end_and_rays_inside():
    sdf = spheres_sdf(CENTRES[:1], RADII[:1])
    direction = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]])
    t, hit = sphere_trace(sdf, torch.zeros_like(direction), direction, torch.tensor([[3.0, 2.5]]),
                          torch.tensor([[2.0, 3.5]]), 32, 1e-6)
    assert hit.tolist() == [[False, True]] and t[0, 0].item() == 2.0    # empty interval: a miss
    assert t[0, 1].item() == pytest.approx(2.9, abs=1e-5)               # from inside: the exit


# --------------------------------------------------------------------------- implicit differentiation

class ParametricSphere(torch.nn.Module):
    def __init__(self, radius=0.4, centre_z=2.5):
        super().__init__()
        self.radius = torch.nn.Parameter(torch.tensor(radius, dtype=torch.float64))
        self.centre_z = torch.nn.Parameter(torch.tensor(centre_z, dtype=torch.float64))

    def forward(self, points):
        centre = torch.stack([torch.zeros_like(self.centre_z), torch.zeros_like(self.centre_z), self.centre_z])
        return (points - centre).norm(dim=-1) - self.radius


def closed_form_depth(radius, centre_z, v, side):
    """Camera-z of the near (side -1) or far (side +1) root of a ray from the origin."""
    b = centre_z * v[2]
    return v[2] * (b + side * math.sqrt(b * b - centre_z ** 2 + radius ** 2))


@pytest.mark.parametrize("side", [-1, 1])
def test_implicit_depth_gradient_matches_finite_differences(side):
    sphere = ParametricSphere()
    uv = torch.tensor([[[15.5, 15.5], [18.0, 14.0], [12.0, 19.5], [20.0, 17.0], [15.5, 10.5]]],
                      dtype=torch.float64)
    result = trace_front_and_back(sphere, intrinsics(1, torch.float64), uv, 1.9, 3.1, steps=200, epsilon=1e-12)
    t, hit = (result.t_front, result.hit_front) if side < 0 else (result.t_back, result.hit_back)
    assert hit.all()
    camera = torch.zeros_like(result.directions)
    points = implicit_points(sphere, camera, result.directions, t, grad_clamp=1e-6)
    assert torch.equal(points, t[..., None] * result.directions)         # the value is x0
    depth = points[..., 2]
    h = 1e-6
    for ray in range(uv.shape[1]):
        v = result.directions[0, ray].tolist()
        grads = torch.autograd.grad(depth[0, ray], [sphere.radius, sphere.centre_z], retain_graph=True)
        finite = [(closed_form_depth(0.4 + h, 2.5, v, side) - closed_form_depth(0.4 - h, 2.5, v, side)) / (2 * h),
                  (closed_form_depth(0.4, 2.5 + h, v, side) - closed_form_depth(0.4, 2.5 - h, v, side)) / (2 * h)]
        assert [g.item() for g in grads] == pytest.approx(finite, rel=1e-5)

    # normals at the implicit points carry the derivative of the moving hit: n = (x - c) / r
    normals = normals_at(sphere, points)
    (grad_nz,) = torch.autograd.grad(normals[0, 1, 2], [sphere.centre_z])

    def normal_z(centre_z):
        v = result.directions[0, 1].tolist()
        z = closed_form_depth(0.4, centre_z, v, side)
        return (z - centre_z) / 0.4
    assert grad_nz.item() == pytest.approx((normal_z(2.5 + h) - normal_z(2.5 - h)) / (2 * h), rel=1e-5)


@pytest.mark.parametrize("g_dot_v, dt_dr", [(0.5, 2.0), (-0.5, -2.0), (0.05, 10.0), (-0.05, -10.0), (0.0, 10.0)])
def test_grad_clamp_bounds_the_step_at_grazing_hits_with_its_sign(g_dot_v, dt_dr):
    """f = |x - c| - r has df/dr = -1, so the hit moves by dt/dr = 1 / (g . v) along the ray;
    with grad_clamp 0.1, |g . v| < 0.1 is replaced by 0.1 with g . v's sign (0 counts as +)."""
    sphere = ParametricSphere()
    normal = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)        # the top of the sphere
    tangent = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    hit = torch.tensor([0.0, 0.0, 2.5], dtype=torch.float64) + 0.4 * normal
    v = (g_dot_v * normal + math.sqrt(1 - g_dot_v ** 2) * tangent).reshape(1, 1, 3)
    points = implicit_points(sphere, hit - v, v, torch.ones(1, 1, dtype=torch.float64), grad_clamp=0.1)
    (grad,) = torch.autograd.grad((points * v).sum(), [sphere.radius])
    assert grad.item() == pytest.approx(dt_dr, rel=1e-9)
