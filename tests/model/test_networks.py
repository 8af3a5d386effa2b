"""Networks g, h (model.unet) and f, s (model.fields): shapes, gradient flow, geometric init, sampling.

    .venv/bin/python -m pytest tests/model/test_networks.py -q -s     # -s prints the parameter counts
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from model.config import NetworkConfig, paper, tiny
from model.fields import (ConditionedField, PositionalEncoding, SDFField, ShadingNet, SharpSoftplus, count_parameters,
                          project, sample_features)
from model.normalise import SCENE_HALF_EXTENT_M
from model.unet import FeatureNet, GeneratorNet, timestep_embedding

CFG = tiny().network
B = 2


def camera(size: int, fov_deg: float = 30.0, batch: int = B, dtype=torch.float32) -> torch.Tensor:
    """dataprep.render.cameras.perspective's K: principal point at the image centre, pixel centres at integers."""
    fx = (size / 2) / math.tan(math.radians(fov_deg) / 2)
    K = torch.tensor([[fx, 0.0, (size - 1) / 2], [0.0, fx, (size - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(batch, 3, 3).clone()


def all_grads_nonzero(module: torch.nn.Module) -> list[str]:
    """Names of parameters whose gradient is missing or exactly zero (empty list = all flow)."""
    return [name for name, p in module.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]


def inputs(cfg: NetworkConfig = CFG, batch: int = B):
    torch.manual_seed(0)
    r = cfg.resolution
    return torch.randn(batch, 14, r, r), torch.rand(batch, 3, r, r) * 2 - 1, torch.randint(0, 1000, (batch,))


# --- timestep embedding and U-Nets -----------------------------------------------------------------------------

def test_timestep_embedding():
    emb = timestep_embedding(torch.tensor([0, 1, 999]), 64)
    assert emb.shape == (3, 64)
    assert torch.equal(emb[0, :32], torch.ones(32)) and torch.equal(emb[0, 32:], torch.zeros(32))   # cos 0, sin 0
    assert (emb[1] - emb[2]).abs().max() > 0.1
    assert timestep_embedding(torch.tensor([5]), 7).shape == (1, 7)


def test_unet_shapes_and_gradient_flow():
    g, h = FeatureNet(CFG), GeneratorNet(CFG)
    x_t, image, t = inputs()
    features, light, t_emb = g(x_t, image, t)
    assert features.shape == (B, CFG.feature_dim, CFG.resolution, CFG.resolution)
    assert light.shape == (B, CFG.light_dim) and t_emb.shape == (B, CFG.time_dim)
    assert torch.equal(t_emb, g.time_embedding(t))
    x0_bar = h(features, t)
    assert x0_bar.shape == (B, 14, CFG.resolution, CFG.resolution)
    assert x0_bar.abs().max() <= 1.0

    torch.manual_seed(1)
    # Random projections rather than sums, so no output can cancel its own gradient.
    loss_g = (features * torch.randn_like(features)).sum() + (light * torch.randn_like(light)).sum()
    loss_g.backward(retain_graph=True)
    assert all_grads_nonzero(g) == []
    g.zero_grad()
    (x0_bar * torch.randn_like(x0_bar)).sum().backward()
    assert all_grads_nonzero(h) == []
    # h's loss reaches all of g through the features (hybrid diffusion), except the light head l(I), which only
    # the shading losses train.
    assert all_grads_nonzero(g) == ["light.weight", "light.bias"]


def test_resolution_must_divide():
    with pytest.raises(ValueError, match=r"resolution.*g_channels"):
        FeatureNet(dataclasses.replace(CFG, resolution=62))            # g_channels has 3 levels: needs 4 | 62
    with pytest.raises(ValueError, match="h_channels"):
        GeneratorNet(dataclasses.replace(CFG, resolution=68, h_channels=(8, 8, 8, 8)))     # needs 8 | 68
    g = FeatureNet(dataclasses.replace(CFG, resolution=32))
    with pytest.raises(ValueError, match="g_channels"):
        g(torch.zeros(1, 14, 30, 32), torch.zeros(1, 3, 30, 32), torch.zeros(1, dtype=torch.long))


# --- f: encoding, projection, sampling --------------------------------------------------------------------------

def test_positional_encoding():
    pe = PositionalEncoding(2)
    p = torch.tensor([[0.25, -0.5, 1.0]])
    out = pe(p)
    assert pe.dim == 15 and out.shape == (1, 15)
    expected = torch.cat([p, torch.sin(math.pi * p), torch.sin(2 * math.pi * p),
                          torch.cos(math.pi * p), torch.cos(2 * math.pi * p)], dim=-1)
    torch.testing.assert_close(out, expected)


def test_project_matches_pinhole():
    K = torch.tensor([[[100.0, 0.0, 31.5], [0.0, 120.0, 30.0], [0.0, 0.0, 1.0]],
                      [[50.0, 0.0, 10.0], [0.0, 50.0, 20.0], [0.0, 0.0, 1.0]]])
    p = torch.tensor([[[0.2, -0.1, 2.0], [0.0, 0.0, 3.0]], [[0.2, -0.1, 2.0], [1.0, 2.0, 4.0]]])
    uv = project(p, K)
    expected = torch.tensor([[[100 * 0.1 + 31.5, 120 * -0.05 + 30.0], [31.5, 30.0]],
                             [[50 * 0.1 + 10.0, 50 * -0.05 + 20.0], [50 * 0.25 + 10.0, 50 * 0.5 + 20.0]]])
    torch.testing.assert_close(uv, expected)
    ortho = project(p, K, orthographic=True)
    torch.testing.assert_close(ortho[0, 0], torch.tensor([100 * 0.2 + 31.5, 120 * -0.1 + 30.0]))


def test_sample_features_exact_and_bilinear():
    H, W = 4, 5
    fm = torch.arange(2 * 2 * H * W, dtype=torch.float32).reshape(2, 2, H, W) ** 1.5   # not linear in u, v
    vv, uu = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    uv = torch.stack([uu, vv], dim=-1).reshape(1, -1, 2).float().expand(2, -1, -1)
    out = sample_features(fm, uv)                                   # (2, H*W, 2)
    torch.testing.assert_close(out, fm.flatten(2).transpose(1, 2))  # integer pixel centres: exact

    f = fm[1, 0]
    uv = torch.tensor([[[0.5, 0.0], [0.5, 0.5], [1.25, 2.0], [4.0, 3.0], [-5.0, -5.0], [2.0, 10.0]]])
    out = sample_features(fm[1:], uv)[0, :, 0]
    expected = torch.stack([
        (f[0, 0] + f[0, 1]) / 2,
        (f[0, 0] + f[0, 1] + f[1, 0] + f[1, 1]) / 4,
        0.75 * f[2, 1] + 0.25 * f[2, 2],
        f[3, 4],                                                    # the last pixel centre is inside
        torch.tensor(0.0), torch.tensor(0.0),                       # outside the image: zeros
    ])
    torch.testing.assert_close(out, expected)


# --- f: geometric init, gradients -------------------------------------------------------------------------------

def conditioned(cfg: NetworkConfig = CFG, dtype=torch.float32, z_ref: float = 2.5):
    torch.manual_seed(0)
    f = SDFField(cfg).to(dtype)
    r = cfg.resolution
    features = torch.randn(B, cfg.feature_dim, r, r, dtype=dtype, requires_grad=True)
    return f, features, ConditionedField(f, features, camera(r, dtype=dtype), torch.full((B,), z_ref, dtype=dtype))


def subnormal_count(x: torch.Tensor) -> int:
    tiny_normal = torch.finfo(x.dtype).tiny
    return int(((x != 0) & (x.abs() < tiny_normal)).sum())


def test_sharp_softplus_is_softplus_without_subnormals():
    reference, sharp = torch.nn.Softplus(beta=100), SharpSoftplus(beta=100)
    x = torch.linspace(-50.0, 5.0, 200_001).requires_grad_(True)
    y_ref, y = reference(x), sharp(x)
    (g_ref,) = torch.autograd.grad(y_ref.sum(), x, create_graph=True)
    (g,) = torch.autograd.grad(y.sum(), x, create_graph=True)
    (h_ref,) = torch.autograd.grad(g_ref.sum(), x)
    (h,) = torch.autograd.grad(g.sum(), x)
    assert subnormal_count(y_ref) > 100 and subnormal_count(g_ref) > 100   # control: the case is exercised
    assert subnormal_count(y) == subnormal_count(g) == subnormal_count(h) == 0
    above = x.detach() >= SharpSoftplus.FLOOR
    for ours, theirs in ((y, y_ref), (g, g_ref), (h, h_ref)):          # the same floats where not clamped
        assert torch.equal(ours.detach()[above], theirs.detach()[above])
    # Below the floor: the function moves by less than its value at the floor, the derivatives become 0.
    floor_value = math.log1p(math.exp(100 * SharpSoftplus.FLOOR)) / 100
    assert ((y - y_ref).detach()[~above].abs().max() <= floor_value <= 1e-27)
    assert (g.detach()[~above] == 0).all() and (g_ref.detach()[~above].abs() < 1e-25).all()


def test_sdf_field_matches_torch_softplus_field():
    """f with SharpSoftplus against the same weights with torch's Softplus(100): d, albedo and the
    gradient the Eikonal and normal losses use agree to float32 rounding, while torch's activation
    produces subnormal hidden values on the same points (what made f 1.75x slower on an Intel Xeon)."""
    torch.manual_seed(4)
    ours = SDFField(CFG)
    with torch.no_grad():
        for p in ours.parameters():
            p.add_(0.05 * torch.randn_like(p))
    theirs = SDFField(CFG)
    theirs.load_state_dict(ours.state_dict())
    theirs.act = torch.nn.Softplus(beta=100)
    p = (torch.rand(B, 4096, 3) * 2 - 1).requires_grad_(True)
    feature = torch.randn(B, 4096, CFG.feature_dim)
    results = []
    for field in (ours, theirs):
        d, albedo = field(p, feature)
        (grad,) = torch.autograd.grad(d.sum(), p, create_graph=True)
        (second,) = torch.autograd.grad(grad.square().sum(), p)
        results.append((d, albedo, grad, second))
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        first_layer = ours.layers[0](torch.cat([ours.pe(p), feature], dim=-1))      # the same weights in both
        assert subnormal_count(theirs.act(first_layer)) > 0 and subnormal_count(ours.act(first_layer)) == 0


def test_geometric_init_is_a_sphere_in_the_frustum():
    f, _, field = conditioned()
    z_ref, radius = 2.5, CFG.init_radius
    centre = torch.tensor([0.0, 0.0, z_ref])
    dirs = torch.nn.functional.normalize(torch.randn(B, 256, 3), dim=-1)
    with torch.no_grad():
        d, albedo = field(centre.expand(B, 1, 3))
        assert d.shape == (B, 1) and albedo.shape == (B, 1, 3)
        assert (d + radius).abs().max() < 0.05, d
        for r in (0.1, 0.3, 0.5):
            d, albedo = field(centre + dirs * r * SCENE_HALF_EXTENT_M)
            assert (d - (r - radius)).abs().max() < 0.05, (r, d)
        assert ((albedo > 0.4) & (albedo < 0.6)).all()                    # mid-grey at init
    uv = project(centre + dirs * radius * SCENE_HALF_EXTENT_M, camera(CFG.resolution))
    assert ((uv >= 0) & (uv <= CFG.resolution - 1)).all()                # the initial surface is in view


def test_sdf_gradient_matches_finite_differences():
    f, features, field = conditioned(dtype=torch.float64)
    with torch.no_grad():                      # leave the init so the feature path contributes to the gradient
        for p in f.parameters():
            p.add_(0.05 * torch.randn_like(p))
    torch.manual_seed(2)
    points = torch.tensor([0.0, 0.0, 2.5], dtype=torch.float64) + 0.4 * torch.randn(B, 16, 3, dtype=torch.float64)
    d, albedo, grad = field.sdf_and_gradient(points)
    assert grad.shape == (B, 16, 3)
    step = 1e-6
    fd = torch.zeros_like(points)
    with torch.no_grad():
        for k in range(3):
            offset = torch.zeros(3, dtype=torch.float64)
            offset[k] = step
            fd[..., k] = (field(points + offset)[0] - field(points - offset)[0]) / (2 * step)
    torch.testing.assert_close(grad.detach(), fd, rtol=1e-4, atol=1e-4 * fd.abs().max().item())
    # The same gradient under no_grad (e.g. mesh vertex normals), detached.
    with torch.no_grad():
        d2, _, grad2 = field.sdf_and_gradient(points)
    assert not grad2.requires_grad and not d2.requires_grad
    torch.testing.assert_close(grad2, grad.detach())


def test_field_gradient_flow():
    f, features, field = conditioned()
    torch.manual_seed(3)
    points = torch.tensor([0.0, 0.0, 2.5]) + 0.3 * torch.randn(B, 64, 3)
    d, albedo, grad = field.sdf_and_gradient(points)
    eikonal = (grad.norm(dim=-1) - 1.0).square().mean()
    loss = d.square().mean() + (albedo * torch.rand_like(albedo)).sum() + eikonal
    loss.backward()
    assert all_grads_nonzero(f) == []          # zero-initialised input columns get gradients too
    # At init d and albedo ignore the image feature (its input columns are zero, as IDR's encoding), so g gets
    # no gradient from f yet; one optimiser step makes those columns non-zero and the feature path opens.
    assert features.grad.abs().max() == 0
    torch.optim.SGD(f.parameters(), lr=1e-2).step()
    f.zero_grad()
    features.grad = None
    d, albedo, grad = field.sdf_and_gradient(points)
    (d.square().mean() + albedo.sum() + (grad.norm(dim=-1) - 1.0).square().mean()).backward()
    assert features.grad.abs().max() > 0
    assert all_grads_nonzero(f) == []


# --- s ------------------------------------------------------------------------------------------------------------

def test_shading_shapes_broadcast_and_gradient():
    torch.manual_seed(0)
    s = ShadingNet(CFG)
    light = torch.randn(B, CFG.light_dim, requires_grad=True)
    t_emb = torch.randn(B, CFG.time_dim, requires_grad=True)
    normals_img = torch.nn.functional.normalize(torch.randn(B, 8, 6, 3), dim=-1)
    normals_pts = torch.nn.functional.normalize(torch.randn(B, 10, 3), dim=-1)
    img, pts = s(normals_img, light, t_emb), s(normals_pts, light, t_emb)
    assert img.shape == (B, 8, 6, 3) and pts.shape == (B, 10, 3)
    assert (img >= 0).all() and (pts >= 0).all()
    # Batch element b uses its own light and timestep: same as running it alone.
    torch.testing.assert_close(img[1:], s(normals_img[1:], light[1:], t_emb[1:]))
    (img * torch.rand_like(img)).sum().backward()
    assert all_grads_nonzero(s) == []
    assert light.grad.abs().sum() > 0 and t_emb.grad.abs().sum() > 0


# --- sizes ----------------------------------------------------------------------------------------------------------

def conv(i, o, k=3): return i * o * k * k + o                # noqa: E704 - parameter counts by hand
def linear(i, o): return i * o + o                          # noqa: E704
def norm(c): return 2 * c                                   # noqa: E704 - GroupNorm's weight and bias


def resblock(i, o, td):
    return norm(i) + conv(i, o) + linear(td, o) + norm(o) + conv(o, o) + (conv(i, o, 1) if i != o else 0)


def unet(in_ch, out_ch, channels, td):
    """The U-Net of model/unet.py's docstring: stem, one block per level (stride-2 conv between), a
    bottleneck block, decoder blocks on [up, skip] with nearest + conv upsampling, GroupNorm + conv head."""
    total, prev = conv(in_ch, channels[0]), channels[0]
    for level, ch in enumerate(channels):
        total += resblock(prev, ch, td) + (conv(ch, ch) if level < len(channels) - 1 else 0)
        prev = ch
    total += resblock(prev, prev, td)
    for level in reversed(range(len(channels))):
        total += resblock(prev + channels[level], channels[level], td) + (conv(channels[level], channels[level]) if level else 0)
        prev = channels[level]
    return total + norm(prev) + conv(prev, out_ch)


def expected_counts(cfg: NetworkConfig) -> dict[str, int]:
    td, pe = cfg.time_dim, 3 * (1 + 2 * cfg.pe_frequencies)
    time_mlp = 2 * linear(td, td)
    f_in = pe + cfg.feature_dim
    f = sum(linear(f_in if i == 0 else cfg.f_hidden + (f_in if i == cfg.f_layers // 2 else 0), cfg.f_hidden)
            for i in range(cfg.f_layers)) + linear(cfg.f_hidden, 4)
    s = linear(3 + cfg.light_dim + td, cfg.s_hidden) + linear(cfg.s_hidden, cfg.s_hidden) + linear(cfg.s_hidden, 3)
    return {"g": time_mlp + unet(14 + 3, cfg.feature_dim, cfg.g_channels, td) + linear(cfg.g_channels[-1], cfg.light_dim),
            "h": time_mlp + unet(cfg.feature_dim, 14, cfg.h_channels, td), "f": f, "s": s}


def test_parameter_counts_match_the_architecture_and_the_docs():
    """Counts by hand from the documented architecture (above), and the table of docs/model.md."""
    table = {}
    for line in (Path(__file__).resolve().parents[2] / "docs" / "model.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] in ("tiny", "paper") and len(cells) == 6:
            table[cells[0]] = [int(c.replace(",", "")) for c in cells[1:]]
    for name, cfg in (("tiny", CFG), ("paper", paper().network)):
        nets = {"g": FeatureNet(cfg), "h": GeneratorNet(cfg), "f": SDFField(cfg), "s": ShadingNet(cfg)}
        counts = {key: count_parameters(net) for key, net in nets.items()}
        print(f"\n{name} parameter counts: " + ", ".join(f"{k} {v:,}" for k, v in counts.items())
              + f", total {sum(counts.values()):,}")
        assert counts == expected_counts(cfg)
        assert table[name] == [*counts.values(), sum(counts.values())], f"docs/model.md's {name} row is out of date"