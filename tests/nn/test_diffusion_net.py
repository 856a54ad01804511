"""DiffusionNet: reference names, batching over frames, both code paths, operators, golden vectors."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from scantalk.errors import ConfigError, MeshError, OperatorError
from scantalk.nn import diffusion_net as dn
from scantalk.nn.diffusion_net import (
    DIFFUSION_TIME_MIN,
    DiffusionNet,
    TorchOperators,
    fused,
    reference,
)
from tests.support.models import flame_ops_from_npz, sphere_ops, sphere_surface


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(1234)


def _close(a: torch.Tensor, b: torch.Tensor, rel: float = 1e-5) -> None:
    """max |a - b| <= rel * max |b| (float32 summation-order differences)."""
    err = float((a - b).abs().max() / b.abs().max())
    assert err <= rel, err


def _reference_keys(c_in: int, c_out: int, width: int = 32, n_block: int = 4) -> dict[str, tuple[int, ...]]:
    keys = {"first_lin.weight": (width, c_in), "first_lin.bias": (width,),
            "last_lin.weight": (c_out, width), "last_lin.bias": (c_out,)}
    for b in range(n_block):
        p = f"block_{b}."
        keys[p + "diffusion.diffusion_time"] = (width,)
        keys[p + "gradient_features.A_re.weight"] = (width, width)
        keys[p + "gradient_features.A_im.weight"] = (width, width)
        for i, shape in enumerate([(width, 3 * width), (width, width), (width, width)]):
            keys[p + f"mlp.miniMLP_mlp_layer_{i:03d}.weight"] = shape
            keys[p + f"mlp.miniMLP_mlp_layer_{i:03d}.bias"] = (shape[0],)
    return keys


def _randomized(net: DiffusionNet, seed: int = 0) -> DiffusionNet:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for blk in net.blocks:
            t = blk.diffusion.diffusion_time
            t.copy_(torch.exp(torch.empty(t.shape).uniform_(np.log(1e-4), np.log(1e-2), generator=g)))
    return net


@pytest.mark.parametrize("dropout", [False, True])
def test_parameter_names_are_the_references(dropout):
    net = DiffusionNet(64, 3, dropout=dropout)
    got = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert got == _reference_keys(64, 3)
    names = [n for n, _ in net.block_0.mlp.named_children()]
    expected = ["miniMLP_mlp_layer_000", "miniMLP_mlp_act_000"]
    expected += (["miniMLP_mlp_layer_dropout_001"] if dropout else []) + ["miniMLP_mlp_layer_001", "miniMLP_mlp_act_001"]
    expected += (["miniMLP_mlp_layer_dropout_002"] if dropout else []) + ["miniMLP_mlp_layer_002"]
    assert names == expected
    assert float(net.block_0.diffusion.diffusion_time.detach().abs().max()) == 0.0  # reference init


@pytest.mark.parametrize("row_tile", [4096, 50])  # one vertex tile / many (incl. a ragged last one)
def test_batch_equals_per_frame_loop_both_paths(row_tile, monkeypatch):
    monkeypatch.setattr(dn.DiffusionNetBlock, "row_tile", row_tile)
    ops = sphere_ops()
    net = _randomized(DiffusionNet(5, 4, width=8, n_block=2, mlp_hidden=(8, 8)))
    x = torch.randn(7, ops.num_vertices, 5)
    loop = torch.stack([net(x[i], ops) for i in range(7)])  # (V, C) inputs, one frame at a time
    with torch.no_grad():
        fast = net(x, ops, frame_chunk=3)
        fast_one = net(x, ops, frame_chunk=100)
    slow = net(x, ops, frame_chunk=3)  # autograd path
    assert slow.requires_grad
    for y in (fast, fast_one, slow):
        assert y.shape == (7, ops.num_vertices, 4)
        _close(y.detach(), loop.detach())


@pytest.mark.parametrize("row_tile", [4096, 30])
def test_forward_broadcast_equals_concatenated_input(row_tile, monkeypatch):
    monkeypatch.setattr(dn.DiffusionNetBlock, "row_tile", row_tile)
    ops = sphere_ops()
    v = ops.num_vertices
    net = _randomized(DiffusionNet(10, 3, width=8, n_block=3, mlp_hidden=(8,)), seed=1)
    per_vertex, per_frame = torch.randn(v, 6), torch.randn(5, 4)
    full = torch.cat([per_vertex[None].expand(5, v, 6), per_frame[:, None].expand(5, v, 4)], -1)
    ref = net(full, ops)
    with torch.no_grad():
        fast = net.forward_broadcast(per_vertex, per_frame, ops, frame_chunk=2)
    slow = net.forward_broadcast(per_vertex, per_frame, ops, frame_chunk=2)
    _close(fast, ref.detach())
    _close(slow.detach(), ref.detach())
    # geometry first: swapping the parts changes the result
    swapped = torch.cat([per_frame[:, None].expand(5, v, 4), per_vertex[None].expand(5, v, 6)], -1)
    assert (net(swapped, ops) - ref).abs().max() > 1e-3


@pytest.mark.parametrize("dropout", [False, True])
def test_fused_network_equals_the_reference_layers(dropout):
    """The batched, fused network computes the readable per-frame reference (same parameters), both paths."""
    ops = sphere_ops()
    ref = _randomized(reference.DiffusionNet(6, 3, width=8, n_block=3, mlp_hidden=(8, 8), dropout=dropout), seed=3)
    net = DiffusionNet(6, 3, width=8, n_block=3, mlp_hidden=(8, 8), dropout=dropout)
    net.load_state_dict(ref.state_dict(), strict=True)
    ref.eval()
    net.eval()
    v = ops.num_vertices
    x = torch.randn(5, v, 6)
    per_vertex, per_frame = torch.randn(v, 4), torch.randn(5, 2)
    want = torch.stack([ref(x[i], ops) for i in range(5)]).detach()
    want_b = torch.stack([ref(torch.cat([per_vertex, per_frame[i].expand(v, 2)], -1), ops) for i in range(5)]).detach()
    with torch.no_grad():
        fast = net(x, ops, frame_chunk=2)
        broadcast = net.forward_broadcast(per_vertex, per_frame, ops)
    _close(fast, want)
    _close(net(x, ops, frame_chunk=3).detach(), want)  # autograd path
    _close(broadcast, want_b)


def test_diffusion_matches_dense_formula_float64():
    v_, f_, surf = sphere_surface()
    ops = TorchOperators.from_surface(surf, dtype=torch.float64)
    layer = dn.LearnedTimeDiffusion(3).double()
    with torch.no_grad():
        layer.diffusion_time.copy_(torch.tensor([-1.0, 1e-4, 1e-2], dtype=torch.float64))  # negative -> clamped
    x = torch.randn(ops.num_vertices, 2, 3, dtype=torch.float64)
    got = layer(x, ops).detach()
    t = np.array([DIFFUSION_TIME_MIN, 1e-4, 1e-2])
    phi, lam, m = surf.evecs, surf.evals, surf.mass
    for j in range(3):
        want = phi @ (np.exp(-lam * t[j])[:, None] * (phi.T @ (m[:, None] * x[:, :, j].numpy())))
        np.testing.assert_allclose(got[:, :, j].numpy(), want, rtol=1e-10, atol=1e-12)


def test_gradients_reach_every_parameter_including_zero_times():
    ops = sphere_ops()
    net = DiffusionNet(3, 2, width=8, n_block=2, mlp_hidden=(8, 8))
    x = torch.randn(3, ops.num_vertices, 3)
    net(x, ops).pow(2).sum().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    # the diffusion times start at 0 (< 1e-8): the projected clamp lets the ones that want to grow move
    grads = torch.cat([b.diffusion.diffusion_time.grad for b in net.blocks])
    assert (grads != 0).any()
    assert (grads <= 0).all()  # only descent directions that increase t pass at the bound


def test_heat_coefficients_never_denormal():
    evals = torch.tensor([0.0, 10.0, 2e4])
    c = dn.heat_coefficients(evals, torch.tensor([1e-4, 4.4e-3]))
    assert c[0, 0] == 1.0 and torch.isclose(c[1, 1], torch.exp(torch.tensor(-0.044)))
    assert c[2, 1] == 0.0  # exp(-88) would be a float32 denormal (slow GEMMs); flushed to 0
    tiny = torch.finfo(torch.float32).tiny
    assert bool(((c == 0) | (c >= tiny)).all())


def test_projected_clamp_gradient_rule():
    t = torch.tensor([-1.0, 0.5, -2.0], requires_grad=True)
    y = reference.ClampMinProjected.apply(t, 1e-8)
    assert torch.equal(y.detach(), torch.tensor([1e-8, 0.5, 1e-8]))
    (y * torch.tensor([1.0, 1.0, -1.0])).sum().backward()
    # index 0 wants to decrease (grad > 0): blocked; index 2 wants to increase: passes
    assert torch.equal(t.grad, torch.tensor([0.0, 1.0, -1.0]))


def test_sparse_gradient_products_and_backward():
    _, _, surf = sphere_surface()
    ops = TorchOperators.from_surface(surf, dtype=torch.float64)
    assert ops.grad_x.layout == torch.sparse_csr and ops.grad_y.layout == torch.sparse_csr
    x = torch.randn(ops.num_vertices, 5, dtype=torch.float64, requires_grad=True)
    gx, gy = ops.gradients(x)
    np.testing.assert_allclose(gx.detach().numpy(), surf.grad_x @ x.detach().numpy(), rtol=1e-12)
    np.testing.assert_allclose(gy.detach().numpy(), surf.grad_y @ x.detach().numpy(), rtol=1e-12)
    assert torch.autograd.gradcheck(lambda z: torch.cat(ops.gradients(z)), (x[:, :2].detach().requires_grad_(),))
    out = torch.empty(2 * ops.num_vertices, 5, dtype=torch.float64)
    ops.stacked_gradient_into(x.detach(), out)
    torch.testing.assert_close(out, torch.cat([gx, gy]).detach())
    assert ops.supports_tiled_gradient
    tile = torch.empty(2 * 40, 5, dtype=torch.float64)
    ops.tile_gradient_into(30, 70, x.detach(), tile)
    torch.testing.assert_close(tile, torch.cat([gx[30:70], gy[30:70]]).detach())


def test_operator_constructors_and_validation():
    _, _, surf = sphere_surface()
    gx, gy = surf.grad_x.tocoo(), surf.grad_y.tocoo()
    a = TorchOperators.from_surface(surf)
    b = TorchOperators.from_arrays(surf.mass, surf.evals, surf.evecs, (gx.row, gx.col, gx.data),
                                   (gy.row, gy.col, gy.data))
    c = TorchOperators.from_arrays(surf.mass, surf.evals, surf.evecs, a.grad_x, a.grad_y, k_eig=16)
    assert c.k_eig == 16 and c.evecs.shape == (surf.mass.shape[0], 16)
    x = torch.randn(a.num_vertices, 4)
    torch.testing.assert_close(torch.cat(a.gradients(x)), torch.cat(b.gradients(x)))
    assert a.to(dtype=torch.float64).evecs.dtype == torch.float64
    with pytest.raises(OperatorError, match="dense"):
        TorchOperators.from_arrays(surf.mass, surf.evals, surf.evecs, surf.grad_x.toarray(), surf.grad_y)
    with pytest.raises(OperatorError, match="do not match"):
        TorchOperators.from_arrays(surf.mass[:-1], surf.evals, surf.evecs, surf.grad_x, surf.grad_y)
    with pytest.raises(OperatorError, match="NaN"):
        bad = surf.mass.copy()
        bad[0] = np.nan
        TorchOperators.from_arrays(bad, surf.evals, surf.evecs, surf.grad_x, surf.grad_y)
    with pytest.raises(OperatorError, match="shape"):
        TorchOperators.from_arrays(surf.mass, surf.evals, surf.evecs, sp.eye(3, format="csr"), surf.grad_y)
    with pytest.raises(OperatorError):
        TorchOperators.from_surface(object())


def test_forward_input_errors():
    ops = sphere_ops()
    net = DiffusionNet(3, 2, width=8, n_block=1)
    with pytest.raises(MeshError, match="vertices"):
        net(torch.randn(1, ops.num_vertices + 1, 3), ops)
    with pytest.raises(ConfigError):
        net(torch.randn(1, ops.num_vertices, 4), ops)
    with pytest.raises(OperatorError, match="float64"):
        net(torch.randn(1, ops.num_vertices, 3, dtype=torch.float64), ops)
    with pytest.raises(ConfigError):
        DiffusionNet(3, 2, width=0)


def test_memory_is_per_chunk_not_per_sequence(monkeypatch):
    """Inference scratch buffers depend on the chunk size, not on T (memory linear in T = just the output)."""
    ops = sphere_ops()
    net = _randomized(DiffusionNet(8, 3, width=8, n_block=2))
    sizes: list[int] = []
    orig = fused.Workspace.get

    def spy(self, name, shape):
        sizes.append(int(np.prod(shape)))
        return orig(self, name, shape)

    monkeypatch.setattr(fused.Workspace, "get", spy)
    peaks = {}
    for t in (8, 40):
        sizes.clear()
        with torch.no_grad():
            y = net.forward_broadcast(torch.randn(ops.num_vertices, 4), torch.randn(t, 4), ops, frame_chunk=4)
        assert y.shape == (t, ops.num_vertices, 3)
        peaks[t] = max(sizes)
    assert peaks[8] == peaks[40] <= 2 * ops.num_vertices * 4 * 32  # (2V, chunk x width) or (V x chunk, 32)


def test_activation_checkpointing_gives_the_same_gradients():
    ops = sphere_ops()
    torch.manual_seed(0)
    a = _randomized(DiffusionNet(6, 3, width=8, n_block=2, frame_chunk=2))
    b = _randomized(DiffusionNet(6, 3, width=8, n_block=2, frame_chunk=2, checkpoint_chunks=True))
    b.load_state_dict(a.state_dict())
    pv, pf = torch.randn(ops.num_vertices, 3), torch.randn(5, 3)
    for net in (a, b):
        net.forward_broadcast(pv, pf, ops).square().mean().backward()
    for (n, p), q in zip(a.named_parameters(), b.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-5, atol=1e-8, msg=n)


def test_dropout_is_active_only_in_training():
    ops = sphere_ops()
    net = DiffusionNet(3, 4, width=8, n_block=2, dropout=True)
    x = torch.randn(2, ops.num_vertices, 3)
    net.eval()
    with torch.no_grad():
        torch.testing.assert_close(net(x, ops), net(x, ops))
    net.train()
    with torch.no_grad():
        assert not torch.allclose(net(x, ops), net(x, ops))


def test_flops_per_item_counts_the_main_products():
    net = DiffusionNet(64, 3)
    f = net.flops_per_item(5023, 35013, 128)
    spectral = 4 * 2 * 5023 * 128 * 32 * 2
    # reference.md: at width 32 the two k=128 spectral GEMMs are 44% of the decoder's FLOPs
    assert 0.42 < spectral / f < 0.46


# ------------------------------------------------------------------------------------------------
# golden vectors (../shared/parity, README section 2)


def _rel(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.shared
def test_diffusionnet_encoder_parity(shared_file):
    from safetensors.torch import load_file

    ops = flame_ops_from_npz(shared_file("parity/operators_FLAME_sample.npz"))
    g = np.load(shared_file("parity/diffusionnet_enc_C3_C32.npz"))
    net = DiffusionNet(3, 32)
    net.load_state_dict(load_file(str(shared_file("parity/diffusionnet_enc_C3_C32.safetensors"))), strict=True)
    net.eval()
    trace: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        y_trace = net(torch.from_numpy(g["x_in"])[None], ops, trace=trace)[0]
        y_fast = net(torch.from_numpy(g["x_in"]), ops)
    assert _rel(y_trace, g["y_out"]) < 1e-5
    assert _rel(y_fast, g["y_out"]) < 1e-5
    np.testing.assert_array_equal(torch.stack([b.diffusion.times() for b in net.blocks]).detach().numpy(),
                                  g["diffusion_times"])
    for key in ("first_lin_out", "block0_x_diffuse", "block0_out", "block1_out", "block2_out", "block3_out"):
        assert _rel(trace[key][0], g[key]) < 1e-5, key
    # gradients of a smooth field cancel: float32 rounding of x_diffuse is amplified (~1e-4 in both codes)
    for key in ("block0_x_grad", "block0_grad_features"):
        assert _rel(trace[key][0], g[key]) < 5e-4, key


@pytest.mark.shared
def test_diffusionnet_decoder_parity(shared_file):
    from safetensors.torch import load_file

    ops = flame_ops_from_npz(shared_file("parity/operators_FLAME_sample.npz"))
    g = np.load(shared_file("parity/diffusionnet_dec_C64_C3_T5.npz"))
    net = DiffusionNet(64, 3)
    net.load_state_dict(load_file(str(shared_file("parity/diffusionnet_dec_C64_C3_T5.safetensors"))), strict=True)
    net.eval()
    geom, audio = torch.from_numpy(g["x_geom"]), torch.from_numpy(g["x_audio"])
    v = geom.shape[0]
    full = torch.cat([geom[None].expand(5, v, 32), audio[:, None].expand(5, v, 32)], -1)
    with torch.no_grad():
        outs = [net(full, ops), net(full, ops, frame_chunk=2),
                net.forward_broadcast(geom, audio, ops), net.forward_broadcast(geom, audio, ops, frame_chunk=3)]
    outs.append(net.forward_broadcast(geom, audio, ops).detach())  # autograd path
    for y in outs:
        assert y.shape == (5, v, 3)
        assert _rel(y, g["y_out"]) < 1e-5


def test_workspace_reuses_one_buffer_per_name_and_grows():
    """Views of one buffer per name (same memory for every shape); a larger request replaces the buffer."""
    ws = fused.Workspace(torch.device("cpu"), torch.float32)
    a = ws.get("h", (4, 3))
    assert ws.get("h", (4, 3)) is a and a.is_contiguous()
    b = ws.get("h", (2, 5))
    assert b.data_ptr() == a.data_ptr() and b.shape == (2, 5)
    big = ws.get("h", (10, 10))  # grows: a new buffer, and the small shapes now view it
    assert big.shape == (10, 10)
    assert ws.get("h", (4, 3)).data_ptr() == big.data_ptr() != a.data_ptr()
    assert ws.get("other", (4, 3)).data_ptr() != big.data_ptr()


def test_fast_gradient_features_equal_tanh():
    """The inference path's tanh(s / 2) = 2 sigmoid(s) - 1 (a faster kernel) is tanh to float32 rounding."""
    s = torch.linspace(-40.0, 40.0, 20001)
    got = fused._tanh_of_half_(s.clone())
    assert float((got.double() - torch.tanh(s.double() / 2)).abs().max()) < 3e-7
    assert bool(torch.isfinite(got).all())


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_frame_workers_give_the_serial_result(workers):
    """The inference path's frame chunks on several Python threads: the same frames, in order."""
    ops = sphere_ops()
    net = _randomized(DiffusionNet(10, 3, width=8, n_block=3, mlp_hidden=(8,)), seed=2)
    per_vertex, per_frame = torch.randn(ops.num_vertices, 6), torch.randn(11, 4)
    x = torch.cat([per_vertex[None].expand(11, -1, -1), per_frame[:, None].expand(-1, ops.num_vertices, -1)], -1)
    ref = torch.stack([net(x[i], ops) for i in range(11)]).detach()  # autograd path, one frame at a time
    net.infer_workers = workers
    intra = torch.get_num_threads()
    with torch.inference_mode():
        got = net.forward_broadcast(per_vertex, per_frame, ops, frame_chunk=2)  # 6 chunks, a ragged last one
        got_plain = net(x, ops, frame_chunk=4)
    assert torch.get_num_threads() == intra  # restored after the parallel section
    _close(got, ref)
    _close(got_plain, ref)


def test_inference_drops_only_modes_with_negligible_heat_coefficients():
    ops = sphere_ops()  # k = 32
    evals = ops.evals
    times = torch.tensor([1e-2, 3e-2])  # exp(-lambda t): the top modes are below 1e-7 in both channels
    coefs = dn.reference.heat_coefficients(evals, times)
    k = dn.fused.significant_modes(coefs, 1e-7)
    assert 1 < k < ops.k_eig
    assert bool((coefs[k:] <= 1e-7).all()) and bool((coefs[k - 1] > 1e-7).any())  # up to the last significant
    assert dn.fused.significant_modes(dn.reference.heat_coefficients(evals, torch.tensor([1e-2, 1e-5])), 1e-7) == 32
    assert dn.fused.significant_modes(coefs, 0.0) == ops.k_eig
    assert dn.fused.significant_modes(torch.zeros(5, 2), 1e-7) == 1
    # a network whose blocks all diffuse far: the truncated fast path equals the full autograd path
    net = _randomized(DiffusionNet(5, 4, width=8, n_block=2, mlp_hidden=(8,)), seed=3)
    with torch.no_grad():
        for blk in net.blocks:
            blk.diffusion.diffusion_time.fill_(float(30.0 / evals[-1]))
    kept = [dn.fused.significant_modes(dn.reference.heat_coefficients(evals, b.diffusion.times())) for b in net.blocks]
    assert max(kept) < ops.k_eig
    x = torch.randn(3, ops.num_vertices, 5)
    slow = net(x, ops)
    with torch.inference_mode():
        fast = net(x, ops)
    _close(fast, slow.detach())
