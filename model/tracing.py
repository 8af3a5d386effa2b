"""Sphere tracing of the implicit surface f_Theta = 0 and its differentiable hit points.

The paper renders 32x32 patches of x0-hat by differentiable ray tracing following IDR (Yariv et
al. 2020, "Multiview Neural Surface Reconstruction by Disentangling Geometry and Appearance"):

1. ``sphere_trace`` finds the ray parameter t of the first surface crossing without autograd
   (Hart 1996, made robust to SDFs that are not true distances, see its docstring);
2. ``implicit_points`` turns the fixed t into points whose derivative w.r.t. the network's
   parameters is the exact derivative of the intersection (IDR eq. 3);
3. ``normals_at`` differentiates f at those points (create_graph=True) for the normal maps.

Everything is in the OpenCV camera frame (docs/format.md): the camera centre is the origin,
+z is the viewing direction, metres (or the model's normalised units: the code is unit-free).
Depth is the camera-frame z of a hit, ``points[..., 2]``, not the distance along the ray.
Back maps are the inverted z-buffer: ``trace_front_and_back`` traces the same pixel line a
second time from the far side toward the camera, so its first hit is the farthest surface.

Shapes: B examples, R rays per example. An ``sdf`` is any callable (B, R, 3) -> (B, R), so an
image-conditioned f can use the batch index to pick its example's features. f and the tracing
always run in float32 or wider, with autocast disabled (float64 inputs stay float64).

    t, hit = sphere_trace(sdf, origins, directions, t_start, t_end, steps=32, epsilon=1e-3)
    points = implicit_points(sdf, origins, directions, t, grad_clamp=0.1)   # differentiable
"""
from __future__ import annotations

import contextlib
import functools
from typing import Callable, NamedTuple

import torch

SDF = Callable[[torch.Tensor], torch.Tensor]      # points (B, R, 3) -> signed distances (B, R)


def _compute_dtype(*tensors: torch.Tensor) -> torch.dtype:
    """The widest floating dtype among the inputs, and never narrower than float32."""
    dtype = torch.float32
    for tensor in tensors:
        if tensor.is_floating_point():
            dtype = torch.promote_types(dtype, tensor.dtype)
    return dtype


def _full_precision(function):
    """Run function with autocast off (CPU and CUDA), so f and the tracing run in float32 or
    wider even when called inside an autocast region (inputs are cast up by the functions)."""
    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        with contextlib.ExitStack() as stack:
            stack.enter_context(torch.autocast("cpu", enabled=False))
            if torch.cuda.is_available():
                stack.enter_context(torch.autocast("cuda", enabled=False))
            return function(*args, **kwargs)
    return wrapper


def _per_ray(value, like: torch.Tensor) -> torch.Tensor:
    """A scalar, a (B,) or a (B, R) value broadcast to like's (B, R) shape, dtype and device."""
    value = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if value.dim() == 1 and like.dim() == 2:
        value = value[:, None]
    return value.expand_as(like)


# --------------------------------------------------------------------------- camera rays

@_full_precision
def pixel_rays(K: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Unit camera-frame directions (B, R, 3) of the pinhole rays through pixel coordinates.

    K: (B, 3, 3) perspective intrinsics (OpenCV, pixels); uv: (B, R, 2) pixel coordinates
    (u = column, v = row; pixel centres are at integer coordinates, docs/format.md). The ray
    starts at the camera centre (the origin) and has v_z > 0, so the point of camera-z z on it
    is at t = z / v_z. Orthographic cameras are not handled here.
    """
    dtype = _compute_dtype(K, uv)
    homogeneous = torch.cat([uv.to(dtype), torch.ones_like(uv[..., :1], dtype=dtype)], dim=-1)
    directions = homogeneous @ torch.linalg.inv(K.to(dtype)).transpose(-1, -2)   # K^-1 [u v 1]^T
    return directions / directions.norm(dim=-1, keepdim=True)


def random_patch(height: int, width: int, patch: int,
                 generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Row and column index grids, each (patch, patch) int64, of a uniformly random
    patch x patch window inside a height x width image (the patches of L_render, paper Implementation Details).

    ``image[..., rows, cols]`` gathers the patch; its pixel coordinates are ``patch_uv``.
    """
    if not (0 < patch <= height and patch <= width):
        raise ValueError(f"a {patch}x{patch} patch does not fit a {height}x{width} image")
    top = int(torch.randint(0, height - patch + 1, (1,), generator=generator))
    left = int(torch.randint(0, width - patch + 1, (1,), generator=generator))
    offsets = torch.arange(patch)
    rows = (top + offsets)[:, None].expand(patch, patch)
    cols = (left + offsets)[None, :].expand(patch, patch)
    return rows, cols


def patch_uv(rows: torch.Tensor, cols: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(P, 2) pixel coordinates (u, v) = (col, row) of the pixels of index grids, row-major."""
    return torch.stack([cols.reshape(-1), rows.reshape(-1)], dim=-1).to(dtype)


# --------------------------------------------------------------------------- sphere tracing

def _refine(evaluate: Callable[[torch.Tensor], torch.Tensor], lo_t: torch.Tensor, lo_d: torch.Tensor,
            hi_t: torch.Tensor, hi_d: torch.Tensor, steps: int) -> torch.Tensor:
    """Root of d in a bracket [lo_t, hi_t] with d(lo) d(hi) <= 0: bisections, then a secant step."""
    for _ in range(steps):
        mid = 0.5 * (lo_t + hi_t)
        d_mid = evaluate(mid)
        lower = d_mid * lo_d > 0                     # same side as lo: the root is in [mid, hi]
        lo_t, lo_d = torch.where(lower, mid, lo_t), torch.where(lower, d_mid, lo_d)
        hi_t, hi_d = torch.where(lower, hi_t, mid), torch.where(lower, hi_d, d_mid)
    secant = lo_t - lo_d * (hi_t - lo_t) / (hi_d - lo_d)
    return torch.where(torch.isfinite(secant), secant, 0.5 * (lo_t + hi_t))


def _march(sdf: SDF, origins: torch.Tensor, directions: torch.Tensor, t_start: torch.Tensor,
           t_end: torch.Tensor, samples: int, dtype: torch.dtype):
    """Uniform samples t_start..t_end on every ray (one call of sdf on (B, R * samples, 3)):
    whether a sign change was found, the bracket of the first one, and the smallest |d|."""
    shape = t_start.shape
    fractions = torch.linspace(0.0, 1.0, samples, dtype=dtype, device=origins.device)
    ts = t_start[..., None] + fractions * (t_end - t_start)[..., None]                 # (B, R, n)
    points = origins[..., None, :] + ts[..., None] * directions[..., None, :]          # (B, R, n, 3)
    d = sdf(points.reshape(*shape[:-1], -1, 3)).to(dtype).reshape(ts.shape)
    change = d[..., :-1] * d[..., 1:] <= 0                                             # (B, R, n-1)
    found = change.any(-1)
    first = change.to(torch.uint8).argmax(-1, keepdim=True)                           # first True
    pick = lambda x, offset: x.gather(-1, first + offset)[..., 0]
    abs_d = torch.where(torch.isfinite(d), d.abs(), torch.inf)
    best_abs, best = abs_d.min(-1, keepdim=True)
    return (found, pick(ts, 0), pick(d, 0), pick(ts, 1), pick(d, 1),
            ts.gather(-1, best)[..., 0], best_abs[..., 0])


@_full_precision
@torch.no_grad()
def sphere_trace(sdf: SDF, origins: torch.Tensor, directions: torch.Tensor,
                 t_start: torch.Tensor, t_end: torch.Tensor, steps: int, epsilon: float, *,
                 step_scale: float = 1.0, max_step: float | None = None,
                 refine_steps: int = 8, march_samples: int = 0,
                 polish_steps: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """First surface crossing of the rays o + t v, t in [t_start, t_end] (no autograd).

    origins, directions: (B, R, 3) (directions need not be unit, t is in their units);
    t_start, t_end: (B, R), or anything that broadcasts (scalar, (B,)). Returns t (B, R) and
    converged (B, R) bool.

    Sphere tracing (Hart 1996) from t_start: t <- t + step_scale * |d(o + t v)|, per ray, until

    - |d| < epsilon: a hit (converged True) at that sample, then polished by ``polish_steps``
      secant steps (the first through it and the sample before), each kept only where it
      lowers |d| (one call of sdf each). |d| < epsilon alone bounds the distance to the surface
      by epsilon / |grad f . v|, loose where |grad f| < 1 (e.g. at geometric initialisation);
      the secant removes that error;
    - d changed sign between two consecutive samples: the ray jumped over the surface, which
      happens when f is not a true distance (|grad f| > 1, as a learned f may be). The crossing
      is bracketed by the last two samples and refined by ``refine_steps`` bisections and a
      final secant step (converged True). A ray that *starts* inside (d < 0) steps forward by
      |d| as well, so it reports where it leaves the solid;
    - the ray reaches t_end (the last sample is taken at exactly t_end, so a crossing just
      before t_end is still bracketed) with neither: a miss (converged False, t = t_end);
    - a non-finite d: a miss;
    - ``steps`` samples were used up: fallback, converged False and t = the visited sample with
      the smallest |d| (where the ray came closest to the surface; IDR uses that point for its
      mask loss on rays that do not hit).

    Sign changes only catch overshoots that land inside. An f steeper than a distance can also
    jump over a whole thin part (both samples outside); three options against that, all off by
    default (plain sphere tracing):

    - step_scale < 1 (e.g. 0.5-0.9): shorter steps, overshooting is rarer, more steps needed.
      (Conversely step_scale > 1, over-relaxation, reaches the surface of an f with |grad f|
      < 1 in fewer steps; the overshoots it causes are caught by the sign-change refinement.)
    - max_step: caps one step, so no part thicker than max_step along the ray is skipped;
    - march_samples > 0: IDR's fallback (Yariv et al. 2020, supp.): every ray that finished
      without a hit is sampled uniformly at march_samples points from t_start to t_end; the
      first sign change found is refined as above (converged True). It costs one call of sdf
      on (B, R * march_samples, 3) points, so sdf must accept any number of points per example.

    Every ray is evaluated at every step (fixed (B, R) shapes so that an image-conditioned sdf
    knows each point's example); the loop stops early once every ray has finished. Cost: at
    most steps + refine_steps + polish_steps evaluations of f on B * R points (+ the march).
    """
    dtype = _compute_dtype(origins, directions)
    origins, directions = origins.to(dtype), directions.to(dtype)
    shape = origins.shape[:-1]
    like = torch.empty(shape, dtype=dtype, device=origins.device)
    t_start, t_end = _per_ray(t_start, like).clone(), _per_ray(t_end, like).clone()

    def evaluate(t: torch.Tensor) -> torch.Tensor:
        return sdf(origins + t[..., None] * directions).to(dtype)

    t = t_start.clone()
    active = t_start <= t_end                       # rays still marching
    hit = torch.zeros(shape, dtype=torch.bool, device=origins.device)
    bracketed = torch.zeros_like(hit)
    miss = ~active
    prev_t, prev_d = t.clone(), torch.zeros_like(t)
    lo_t, lo_d, hi_t, hi_d = t.clone(), torch.zeros_like(t), t.clone(), torch.zeros_like(t)
    best_t, best_abs = t.clone(), torch.full_like(t, float("inf"))
    hit_d = torch.zeros_like(t)
    for step in range(steps):
        if not active.any():
            break
        d = evaluate(t)
        abs_d = d.abs()
        better = active & (abs_d < best_abs)
        best_t, best_abs = torch.where(better, t, best_t), torch.where(better, abs_d, best_abs)

        converged = active & (abs_d < epsilon)
        crossed = active & ~converged & (prev_d * d < 0) if step > 0 else torch.zeros_like(hit)
        broken = active & ~torch.isfinite(d)
        at_end = active & ~converged & ~crossed & (t >= t_end)
        hit |= converged
        hit_d = torch.where(converged, d, hit_d)
        bracketed |= crossed
        miss |= at_end | broken
        lo_t, lo_d = torch.where(crossed, prev_t, lo_t), torch.where(crossed, prev_d, lo_d)
        hi_t, hi_d = torch.where(crossed, t, hi_t), torch.where(crossed, d, hi_d)
        active &= ~(converged | crossed | at_end | broken)

        prev_t, prev_d = torch.where(active, t, prev_t), torch.where(active, d, prev_d)
        advance = step_scale * abs_d
        if max_step is not None:
            advance = advance.clamp(max=max_step)
        t = torch.where(active, torch.minimum(t + advance, t_end), t)

    for _ in range(polish_steps if hit.any() else 0):   # secant steps from the last two samples
        secant = t - hit_d * (t - prev_t) / (hit_d - prev_d)
        candidate = torch.where(hit & torch.isfinite(secant), secant, t)
        candidate_d = evaluate(candidate)
        better = hit & (candidate_d.abs() < hit_d.abs())   # kept only where |d| decreases
        prev_t, prev_d = torch.where(better, t, prev_t), torch.where(better, hit_d, prev_d)
        t, hit_d = torch.where(better, candidate, t), torch.where(better, candidate_d, hit_d)

    if march_samples > 0:                            # IDR's fallback: a dense uniform march
        need = (miss | active) & (t_start <= t_end)
        if need.any():
            found, m_lo_t, m_lo_d, m_hi_t, m_hi_d, m_best_t, m_best_abs = _march(
                sdf, origins, directions, t_start, t_end, march_samples, dtype)
            found &= need
            lo_t, lo_d = torch.where(found, m_lo_t, lo_t), torch.where(found, m_lo_d, lo_d)
            hi_t, hi_d = torch.where(found, m_hi_t, hi_t), torch.where(found, m_hi_d, hi_d)
            bracketed |= found
            miss &= ~found
            active &= ~found
            better = active & (m_best_abs < best_abs)
            best_t = torch.where(better, m_best_t, best_t)

    if bracketed.any():
        t = torch.where(bracketed, _refine(evaluate, lo_t, lo_d, hi_t, hi_d, refine_steps), t)
        hit |= bracketed

    t = torch.where(miss, t_end, t)
    t = torch.where(active, best_t, t)               # ran out of steps: closest visited sample
    return t, hit


class FrontBack(NamedTuple):
    """Front and back traces of the same pixel lines. Every t is measured from the camera
    centre along ``directions`` (unit, v_z > 0), so a hit's point is t * v, its depth t * v_z,
    for the front and the back alike."""
    directions: torch.Tensor      # (B, R, 3) unit pixel ray directions
    t_front: torch.Tensor         # (B, R) nearest crossing (misses: the t of camera-z z_far)
    hit_front: torch.Tensor       # (B, R) bool
    t_back: torch.Tensor          # (B, R) farthest crossing (misses: the t of camera-z z_near)
    hit_back: torch.Tensor        # (B, R) bool
    # Rays that run out of steps have hit False and t at their closest visited sample.


@_full_precision
def trace_front_and_back(sdf: SDF, K: torch.Tensor, uv: torch.Tensor, z_near, z_far,
                         steps: int, epsilon: float, **trace_options) -> FrontBack:
    """Nearest and farthest surface along each pixel's camera ray, between camera-z z_near and
    z_far (scalars, (B,) or (B, R); e.g. the scan's bounding sphere, z_ref -+ radius).

    K: (B, 3, 3), uv: (B, R, 2). The front ray starts at the camera centre from t = z_near / v_z.
    The back ray is the inverted z-buffer of docs/format.md: it starts at the point of camera-z
    z_far on the same line and travels toward the camera (direction -v) for
    (z_far - z_near) / v_z, so its first crossing is the farthest surface; its t is converted
    back to a t along +v from the camera. ``trace_options`` go to ``sphere_trace``.

    The back hit is reported as traced; per docs/format.md the back maps are background
    wherever the front misses, so a caller building x0-hat combines it with ``hit_front``.
    """
    directions = pixel_rays(K, uv)
    v_z = directions[..., 2]
    t_near = _per_ray(z_near, v_z) / v_z
    t_far = _per_ray(z_far, v_z) / v_z
    camera = torch.zeros_like(directions)
    t_front, hit_front = sphere_trace(sdf, camera, directions, t_near, t_far, steps, epsilon,
                                      **trace_options)
    far_points = t_far[..., None] * directions
    s_back, hit_back = sphere_trace(sdf, far_points, -directions, torch.zeros_like(t_far),
                                    t_far - t_near, steps, epsilon, **trace_options)
    return FrontBack(directions, t_front, hit_front, t_far - s_back, hit_back)


# --------------------------------------------------------------------------- differentiable hits

@_full_precision
def implicit_points(sdf_fn: SDF, origins: torch.Tensor, directions: torch.Tensor, t: torch.Tensor,
                    grad_clamp: float = 0.1) -> torch.Tensor:
    """Hit points (B, R, 3) differentiable w.r.t. the parameters of sdf_fn at fixed t (IDR eq. 3).

    With x0 = o + t v (detached), d = sdf_fn(x0) (keeping its graph to the parameters) and
    g = grad_x d at x0 (detached):

        t_theta = t - (d - d.detach()) / clamp(g . v),      points = o + t_theta v.

    Its value is exactly x0; its first derivative w.r.t. a parameter theta is
    -v (df/dtheta) / (g . v), the implicit-function derivative of the crossing of the line with
    f = 0 (exact when x0 is on the surface), for any ray direction, so front hits (g . v < 0)
    and back hits (g . v > 0) use the same formula. ``clamp`` keeps |g . v| >= grad_clamp with
    g . v's sign (0 counts as +): at grazing hits g . v -> 0 and the true derivative blows up,
    so the step is bounded there (RenderConfig.grad_clamp). Use it on converged rays; o and v
    are used as given (the camera is not learned). Runs in float32 or wider, autocast off.
    """
    dtype = _compute_dtype(origins, directions, t)
    origins, directions, t = origins.to(dtype), directions.to(dtype), t.to(dtype).detach()
    with torch.enable_grad():
        x0 = (origins + t[..., None] * directions).detach().requires_grad_(True)
        d = sdf_fn(x0).to(dtype)
        (g,) = torch.autograd.grad(d, x0, torch.ones_like(d), retain_graph=True)
        g_dot_v = (g.detach() * directions.detach()).sum(-1)
        sign = torch.where(g_dot_v < 0, -1.0, 1.0).to(dtype)
        g_dot_v = sign * g_dot_v.abs().clamp(min=grad_clamp)
        t_theta = t - (d - d.detach()) / g_dot_v
        return origins + t_theta[..., None] * directions


@_full_precision
def normals_at(sdf_fn: SDF, points: torch.Tensor) -> torch.Tensor:
    """Unit outward normals (B, R, 3) = grad_x f / |grad_x f| at points, differentiable.

    The gradient is taken with create_graph=True, so a normal loss reaches the parameters both
    through grad f's own dependence on them and through the points (pass ``implicit_points``).
    f is evaluated once more at the points; an f that also outputs albedo can do the same with
    its own single call. Runs in float32 or wider, autocast off.
    """
    points = points.to(_compute_dtype(points))
    with torch.enable_grad():
        if not points.requires_grad:
            points = points.detach().requires_grad_(True)
        d = sdf_fn(points)
        (g,) = torch.autograd.grad(d, points, torch.ones_like(d), create_graph=True)
        return g / g.norm(dim=-1, keepdim=True).clamp(min=1e-12)
