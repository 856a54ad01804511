"""Training-step benchmark: sequences/s and peak memory per dataset topology, sparse vs dense decoder.

    python benchmarks/train.py                 # the paper's model (HuBERT-base, random init), 32 frames
    python benchmarks/train.py --quick         # mel encoder, 8 frames, one timed step (smoke run)
    python benchmarks/train.py --json out.json --frames 32 --steps 2 --encoder hubert

For each topology (FLAME 5023, BIWI_6 3895, Multiface 5471 vertices: the templates of
``../shared/data/meshes/`` when present, else a generated surface of the same vertex count)
one training step (forward, MSE loss, backward, clip_grad_norm_, Adam) of the full ScanTalk
model is timed, in a fresh subprocess per measurement so that the peak RSS belongs to that
configuration alone, with

* ``sparse``: our decoder (sparse gradient operators, frames folded into the channels), and
* ``dense``: OUR network with the gradient operators as dense (V, V) matrices ("our network with
  dense gradients"). It is a LOWER BOUND on the published implementation's cost, not that
  implementation: the published decoder densifies the operators for every frame (its memory is at
  least that of one dense copy, which is what is measured here, and its per-frame copies add
  ``T * 2 * V^2 * 4`` bytes on top, reported as ``published_dense_extra_gb``), and it runs its
  frames one at a time. Both variants get the same warm-up step and the same timed steps.

The step time then gives the expected wall time of the paper's 200-epoch multi-dataset run
(one sequence per step) from the paper's dataset sizes (Sec. 4.1) and the ScanTalk split:

* VOCAset: 12 subjects x 40 sentences = 480 sequences of 3-5 s (60 fps stored, 30 used);
  train split 8 subjects = 320 sequences, ~4 s = 120 frames;
* BIWI(_6): 14 subjects x 40 sentences = 560 (neutral takes), ~5 s at 25 fps = 125 frames;
  train split 10 subjects = 400 sequences;
* Multiface: 13 identities x up to 50 sentences <= 650, ~4 s at 30 fps = 120 frames;
  train split 9 identities <= 450 sequences.

Total: 1170 training steps per epoch (+ 260 validation forwards), 234,000 steps in 200 epochs.
Measured frames are scaled linearly to the datasets' lengths (the cost per frame is constant
in T, docs/reference.md); the audio encoder's cost is scaled the same way.

``--report JSON`` prints the README's training section (table and estimate) from a saved run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SCANTALK_SHARED", REPO.parent / "shared"))

#: name -> (template file under shared/data/meshes, vertex count, fps, seconds per sentence, train sequences)
TOPOLOGIES = {
    "FLAME (VOCAset)": ("flame/FLAME_sample.ply", 5023, 30.0, 4.0, 320),
    "BIWI_6": ("biwi6_templates/F1.obj", 3895, 25.0, 5.0, 400),
    "Multiface": ("multiface_templates/*.ply", 5471, 30.0, 4.0, 450),
}
VAL_SEQUENCES = 80 + 80 + 100
EPOCHS = 200
#: sustained fp32 throughput assumed for the GPU floor estimate (an H100 peaks near 60 TFLOP/s fp32;
#: width-32 DiffusionNet layers and per-step launches reach a fraction of it)
GPU_TFLOPS = 20.0


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _mesh(name: str):
    """(vertices (V, 3) f64 metres, faces (F, 3) i64, source) for a topology."""
    import numpy as np

    rel, nv, *_ = TOPOLOGIES[name]
    if SHARED.is_dir():
        from scantalk.geometry.io import read_mesh

        matches = sorted((SHARED / "data" / "meshes").glob(rel))
        if matches:
            m = read_mesh(matches[0])
            return m.vertices, m.faces, str(matches[0].relative_to(SHARED))
    # generated stand-in with the same vertex count: a bumpy open grid about 0.2 m wide
    n = int(math.ceil(math.sqrt(nv)))
    xs = np.linspace(-0.1, 0.1, n)
    gx, gy = np.meshgrid(xs, xs)
    v = np.stack([gx.ravel(), gy.ravel(), 0.02 * np.cos(12 * gx.ravel()) * np.cos(12 * gy.ravel())], 1)[:nv]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    f = f[(f < nv).all(1)]
    return v, f.astype(np.int64), f"generated grid ({nv} vertices)"


def worker(args: argparse.Namespace) -> dict:
    """One measurement (run in its own process)."""
    import numpy as np
    import torch

    from scantalk.geometry.cache import get_operators
    from scantalk.nn.audio import AudioEncoderConfig
    from scantalk.nn.diffusion_net import TorchOperators
    from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig
    from scantalk.train.losses import mse_loss
    from scantalk.train.step import StepModule

    torch.manual_seed(0)
    device = torch.device(args.device)
    verts, faces, source = _mesh(args.topology)
    t0 = time.perf_counter()
    surf = get_operators(verts, faces, 128)
    ops_s = time.perf_counter() - t0
    if args.encoder == "hubert":
        audio = AudioEncoderConfig(kind="hubert", freeze="cnn")  # hubert-base architecture, random weights
    else:
        audio = AudioEncoderConfig(kind="mel")
    model = ScanTalk(ScanTalkConfig(audio=audio)).to(device)
    torch.nn.init.normal_(model.decoder.last_lin.weight, std=1e-3)  # a non-trivial decoder output
    ops = TorchOperators.from_surface(surf, device=device)
    if args.method == "dense":
        ops = DenseGradientOperators(ops)
    fps = TOPOLOGIES[args.topology][2]
    T = args.frames
    n_samples = int(T / fps * 16000)
    wav = torch.from_numpy(np.random.default_rng(0).standard_normal(n_samples).astype(np.float32) * 0.1).to(device)
    template = torch.from_numpy(verts.astype(np.float32)).to(device)
    target = template[None] + 1e-3 * torch.randn(T, template.shape[0], 3, device=device)
    step_module = StepModule(model, args.frame_chunk)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-4)

    def step() -> None:
        pred = step_module(template, ops, T, waveform=wav)
        loss = mse_loss(pred, target)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    step()  # warm-up (allocations, Adam state)
    sync()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    rss_before = _rss_mb()
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        step()
        sync()
        times.append(time.perf_counter() - t0)
    peak_rss = _peak_rss_mb()  # before the FLOP-counting step below (which keeps extra tensors alive)
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:  # dense GEMMs/convs of one whole step (the scipy sparse products are not seen: < 1%)
        step()
    step_flops = counter.get_total_flops()
    V = int(template.shape[0])
    nnz = int(surf.grad_x.nnz)
    dec = model.decoder
    flops_sparse = dec.flops_per_item(V, nnz, 128)
    flops_dense = dec.flops_per_item(V, V * V, 128)
    out = {
        "topology": args.topology,
        "source": source,
        "method": args.method,
        "encoder": args.encoder,
        "vertices": V,
        "frames": T,
        "step_s": min(times),
        "step_s_all": times,
        "sequences_per_s": 1.0 / min(times),
        "peak_rss_mb": peak_rss,
        "rss_before_step_mb": rss_before,
        "operators_s": ops_s,
        "decoder_gflop_per_frame_forward": (flops_dense if args.method == "dense" else flops_sparse) / 1e9,
        "step_gflop": step_flops / 1e9,
        "published_dense_extra_gb": T * 2 * V * V * 4 / 2**30,
        "frame_chunk": args.frame_chunk,
        "threads": torch.get_num_threads(),
        "device": str(device),
    }
    if device.type == "cuda":
        out["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def _dense_class():
    from scantalk.nn.diffusion_net import TorchOperators

    class _Dense(TorchOperators):
        """The published decoder's operators: the stacked gradient [grad_x; grad_y] as a DENSE (2V, V) matrix."""

        def __init__(self, base: TorchOperators) -> None:  # noqa: D107 - copies the base's fields
            self.__dict__.update(base.__dict__)
            import torch

            gx = base.grad_x.to_dense()
            gy = base.grad_y.to_dense()
            self._dense = torch.cat([gx, gy], 0).contiguous()  # (2V, V)
            self._dense_t = self._dense.t().contiguous()
            self._use_scipy = False

        def _stack_apply(self, x, transpose: bool):  # type: ignore[override]
            return (self._dense_t if transpose else self._dense) @ x.contiguous()

    return _Dense


def DenseGradientOperators(base):  # noqa: N802 - reads like a class
    """Wrap TorchOperators so that every gradient product is a dense (2V, V) matmul."""
    return _dense_class()(base)


def _run_worker(topology: str, method: str, frames: int, steps: int, encoder: str, device: str, chunk: int) -> dict:
    cmd = [sys.executable, __file__, "--worker", "--topology", topology, "--method", method, "--frames", str(frames),
           "--steps", str(steps), "--encoder", encoder, "--device", device, "--frame-chunk", str(chunk)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "src"), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600)
    if proc.returncode != 0:
        return {"topology": topology, "method": method, "error": proc.stderr.strip().splitlines()[-1:] or ["failed"]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _estimate(results: list[dict]) -> dict:
    """Wall time of the paper's 200-epoch multi-dataset run from the measured step times."""
    out: dict[str, dict] = {}
    for method in ("sparse", "dense"):
        total = 0.0
        per_ds = {}
        ok = True
        for name, (_rel, _nv, fps, seconds, n_train) in TOPOLOGIES.items():
            r = next((x for x in results if x.get("topology") == name and x.get("method") == method and "step_s" in x), None)
            if r is None:
                ok = False
                break
            frames = fps * seconds
            step = r["step_s"] * frames / r["frames"]  # linear in T
            per_ds[name] = {"frames_per_sequence": frames, "step_s_at_dataset_length": step,
                            "train_sequences": n_train}
            total += n_train * step
        if not ok:
            continue
        val_factor = 1.0 + VAL_SEQUENCES / sum(t[4] for t in TOPOLOGIES.values()) / 3.0  # a val forward ~ 1/3 step
        epoch_s = total * val_factor
        epoch_flop = val_factor * sum(
            t[4] * next(x for x in results if x.get("topology") == n and x.get("method") == method)["step_gflop"] * 1e9
            * (t[2] * t[3]) / next(x for x in results if x.get("topology") == n and x.get("method") == method)["frames"]
            for n, t in TOPOLOGIES.items()
        )
        out[method] = {
            "per_dataset": per_ds,
            "epoch_s": epoch_s,
            "run_200_epochs_h": epoch_s * EPOCHS / 3600.0,
            "run_200_epochs_pflop": epoch_flop * EPOCHS / 1e15,
            # FLOP-bound floor on a GPU sustaining GPU_TFLOPS on these (small, memory-bound) layers:
            "gpu_floor_200_epochs_h": epoch_flop * EPOCHS / (GPU_TFLOPS * 1e12) / 3600.0,
            "gpu_floor_assumed_tflops": GPU_TFLOPS,
        }
    return out


def report(doc: dict) -> str:
    """The README's training table and 200-epoch estimate, from a saved ``--json`` result."""
    rows: dict[str, dict[str, dict]] = {}
    for r in doc["results"]:
        if "step_s" in r:
            rows.setdefault(r["topology"], {})[r["method"]] = r
    lines = [
        "| topology | V | ours s/step | peak RSS | our network, dense gradients s/step (lower bound on the published) | peak RSS |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, m in rows.items():
        s, d = m.get("sparse"), m.get("dense")
        cells = [f"{s['step_s']:.2f}", f"{s['peak_rss_mb'] / 1024:.1f} GB"] if s else ["-", "-"]
        cells += [f"{d['step_s']:.2f}", f"{d['peak_rss_mb'] / 1024:.1f} GB"] if d else ["-", "-"]
        v = (s or d)["vertices"]
        lines.append(f"| {name} | {v:,} | " + " | ".join(cells) + " |")
    est = doc.get("estimate_200_epochs", {})
    machine = doc.get("machine", {})
    lines.append("")
    if "sparse" in est:
        e = est["sparse"]
        text = (f"The paper's 200-epoch multi-dataset run is {e['run_200_epochs_pflop']:.1f} PFLOP with our decoder "
                f"(at least {e['gpu_floor_200_epochs_h']:.1f} h on one GPU at a sustained "
                f"{e['gpu_floor_assumed_tflops']:.0f} TFLOP/s: a FLOP-count floor, not a GPU measurement)")
        if "dense" in est:
            text += (f", against {est['dense']['run_200_epochs_pflop']:.0f} PFLOP for our network with dense gradients "
                     f"(itself a lower bound on the published code)")
        lines.append(text + ".")
    start = machine.get("load_average_at_start", [float("nan")])[0]
    end = machine.get("load_average_at_end", [float("nan")])[0]
    lines.append(f"{doc['encoder']} encoder, {doc['frames']} frames, {doc['steps']} timed step(s) after one warm-up "
                 f"step for both variants; load average {start:.1f} at the start, {end:.1f} at the end.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None, help="write the results as JSON to this file")
    ap.add_argument("--quick", action="store_true", help="smoke run: mel encoder, 8 frames, one timed step")
    ap.add_argument("--frames", type=int, default=None, help="frames per training sequence (default 32; quick 8)")
    ap.add_argument("--steps", type=int, default=None, help="timed steps after one warm-up (default 2; quick 1)")
    ap.add_argument("--encoder", choices=("hubert", "mel"), default=None,
                    help="audio encoder (default hubert-base architecture as the paper; quick: mel)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--methods", default="sparse,dense", help="comma-separated: sparse,dense")
    ap.add_argument("--frame-chunk", type=int, default=0,
                    help="decode in chunks of N frames with activation checkpointing (optim.frame_chunk; 0 = off)")
    ap.add_argument("--topologies", default=",".join(TOPOLOGIES), help="comma-separated subset of: " + ", ".join(TOPOLOGIES))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--topology", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--method", default="sparse", help=argparse.SUPPRESS)
    ap.add_argument("--report", type=Path, metavar="JSON", help="print the README section of a saved run and exit")
    ap.add_argument("--update-readme", action="store_true", help="with --report: write it into README.md")
    args = ap.parse_args(argv)
    if args.report:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from _common import print_report

        return print_report(args.report, report, "train-benchmark", update=args.update_readme)
    frames = args.frames or (8 if args.quick else 32)
    steps = args.steps or (1 if args.quick else 2)
    encoder = args.encoder or ("mel" if args.quick else "hubert")
    if args.worker:
        args.frames, args.steps, args.encoder = frames, steps, encoder
        print(json.dumps(worker(args)))
        return 0
    load_at_start = list(os.getloadavg())
    results = []
    for name in args.topologies.split(","):
        if name not in TOPOLOGIES:
            ap.error(f"unknown topology {name!r}")
        for method in args.methods.split(","):
            r = _run_worker(name, method, frames, steps, encoder, args.device, args.frame_chunk)
            results.append(r)
            if "error" in r:
                print(f"{name:16s} {method:6s} FAILED: {r['error']}", file=sys.stderr)
    print(f"\nOne training step (forward + MSE + backward + clip + Adam), {encoder} audio encoder, "
          f"{frames} frames, device {args.device}, {results[0].get('threads', '?')} torch threads"
          + (f", decoder frame chunks of {args.frame_chunk} (activation checkpointing)" if args.frame_chunk else ""))
    print(f"{'topology':17s} {'V':>5s} {'method':7s} {'step s':>8s} {'seq/s':>7s} {'s/frame':>8s} "
          f"{'peak RSS MB':>11s} {'dec GFLOP/fr':>12s} {'step GFLOP':>10s}")
    for r in results:
        if "step_s" not in r:
            continue
        print(f"{r['topology']:17s} {r['vertices']:5d} {r['method']:7s} {r['step_s']:8.3f} {r['sequences_per_s']:7.3f} "
              f"{r['step_s'] / r['frames']:8.4f} {r['peak_rss_mb']:11.0f} {r['decoder_gflop_per_frame_forward']:12.2f} "
              f"{r['step_gflop']:10.1f}")
    est = _estimate(results)
    for method, e in est.items():
        print(f"{method}: one multi-dataset epoch ~ {e['epoch_s'] / 60:.1f} min, 200 epochs ~ {e['run_200_epochs_h']:.1f} h "
              f"on this machine ({args.device}); {e['run_200_epochs_pflop']:.1f} PFLOP in all, i.e. at least "
              f"{e['gpu_floor_200_epochs_h']:.1f} h on a GPU sustaining {e['gpu_floor_assumed_tflops']:.0f} TFLOP/s")
    doc = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                       "load_average_at_start": load_at_start, "load_average_at_end": list(os.getloadavg())},
           "frames": frames, "steps": steps, "encoder": encoder, "device": args.device,
           "results": results, "estimate_200_epochs": est,
           "dataset_sizes": {k: {"fps": v[2], "seconds": v[3], "train_sequences": v[4]} for k, v in TOPOLOGIES.items()}}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
