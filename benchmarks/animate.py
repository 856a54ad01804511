"""Whole-process benchmark: the commands a user types, timed from process start to exit.

Every case runs the real console command (``python -m scantalk ...``) in a fresh process and is
timed from spawn to exit (interpreter start, imports, model loading, audio decoding, inference,
writing); CPU time and peak RSS come from ``os.wait4``. Cases (the default model, CPU):

* ``import scantalk`` and ``scantalk --help``;
* the README's first command (``scantalk head`` + ``scantalk animate --text ... -o talk.mp4``) with
  a COLD cache (a fresh ``SCANTALK_CACHE_DIR``: Whisper conversion and operators included);
* ``scantalk animate FLAME_sample.ply 5s.wav -o out.npz`` cold and warm, and 60 s of speech warm,
  each warm case also with the other engine (``--engine torch`` for 5 s, ``--engine numpy`` for 60 s:
  two points of the line that ``engine="auto"``'s vertex-frame rule is drawn from);
* a folder of 20 clips of 2-3.9 s (``--batch``), one process;
* ``scantalk stream`` of 60 s of speech read in real time (latency audio in -> frame out);
* threads: the warm 5 s case with ``--threads 1`` and ``--threads 2``, alone and beside a
  CPU-bound process (a busy loop), and with the automatic choice beside it.

Each timed case is the median of ``--repeats`` runs (default 3; the stream and batch cases run
``--repeats-long`` times, default 1, the thread cases ``--repeats-threads``, default 2). The load average is recorded before and after every case.
Real speech (LibriSpeech from ../shared) is concatenated into the 5 s / 60 s clips.

    python benchmarks/animate.py --json docs/benchmarks/animate.json
    python benchmarks/animate.py --markdown docs/benchmarks/animate.json   # the README table
    python benchmarks/animate.py --markdown docs/benchmarks/animate.json --update-readme
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SCANTALK_SHARED", ROOT.parent / "shared"))
FLAME = SHARED / "data/meshes/flame/FLAME_sample.ply"
SPEECH = [
    "data/audio/librispeech_198-209-0000.ogg",
    "data/audio/librispeech_3436-172162-0000.ogg",
    "data/audio/librispeech_5703-47212-0000.ogg",
]
README_TEXT = "Put the big map back on the table, please."
SCANTALK = [sys.executable, "-m", "scantalk"]
MARK_START = "<!-- animate-benchmark:start -->"
MARK_END = "<!-- animate-benchmark:end -->"
#: Targets of issue 10 (seconds or factors), shown beside the measurements.
TARGETS = {
    "import": ("<= 0.2 s", lambda r: r["wall_s"] <= 0.2),
    "help": ("<= 0.3 s", lambda r: r["wall_s"] <= 0.3),
    "readme_cold": ("<= 15 s", lambda r: r["wall_s"] <= 15.0),
    "animate_5s_warm": ("<= 0.7x audio", lambda r: r["rtf"] <= 0.7),
    "animate_60s_warm": ("<= 0.3x audio", lambda r: r["rtf"] <= 0.3),
}


def load() -> float:
    return round(os.getloadavg()[0], 2)


def timed_rusage(cmd: list[str], env: dict[str, str], cwd: Path) -> dict[str, Any]:
    """Run ``cmd`` as a process: wall (spawn to exit), the child's own CPU seconds and peak RSS
    (``os.wait4``), and its stdout."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out = proc.stdout.read()  # type: ignore[union-attr]
    err = proc.stderr.read()  # type: ignore[union-attr]
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({proc.returncode}):\n{err.decode()[-3000:]}")
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "peak_rss_mb": usage.ru_maxrss / 1024.0,
            "stdout": out.decode(errors="replace")}


def repeat(name: str, cmds: list[list[str]], env: dict[str, str], cwd: Path, n: int,
           fresh_cache: bool = False, audio_s: float | None = None) -> dict[str, Any]:
    """Median of ``n`` runs of a command sequence (a case; each run's wall is the sum over ``cmds``)."""
    runs = []
    before = load()
    for _ in range(n):
        e = dict(env)
        tmp = None
        if fresh_cache:
            tmp = tempfile.mkdtemp(prefix="scantalk-cold-")
            e["SCANTALK_CACHE_DIR"] = tmp
        try:
            parts = [timed_rusage(c, e, cwd) for c in cmds]
        finally:
            if tmp:
                shutil.rmtree(tmp, ignore_errors=True)
        runs.append({"wall_s": sum(p["wall_s"] for p in parts), "cpu_s": sum(p["cpu_s"] for p in parts),
                     "peak_rss_mb": max(p["peak_rss_mb"] for p in parts), "stdout": parts[-1]["stdout"]})
    walls = [r["wall_s"] for r in runs]
    med = runs[walls.index(statistics.median_low(walls))]
    row: dict[str, Any] = {
        "case": name, "runs": n, "wall_s": statistics.median(walls), "wall_all_s": walls,
        "cpu_s": statistics.median(r["cpu_s"] for r in runs), "peak_rss_mb": max(r["peak_rss_mb"] for r in runs),
        "load_before": before, "load_after": load(), "cache": "cold" if fresh_cache else "warm",
    }
    try:
        doc = json.loads(med["stdout"])
        row["threads"] = doc.get("runtime", {}).get("threads")
        row["frame_workers"] = doc.get("runtime", {}).get("frame_workers", doc.get("frame_workers"))
        row["engine"] = doc.get("runtime", {}).get("engine")
        row["report"] = {k: doc[k] for k in ("timings", "latency_s", "frames", "windows", "audio_s", "wall_s",
                                              "setup_s", "compute_s", "threads", "frame_workers",
                                              "encoder_window_s", "window_s", "lookahead_s", "context_s",
                                              "blend") if k in doc}
    except (json.JSONDecodeError, TypeError):
        pass
    if audio_s:
        row["audio_s"] = audio_s
        row["rtf"] = row["wall_s"] / audio_s
    rtf = f"  x{row['rtf']:.2f} real time" if audio_s else ""
    print(f"{name:28s} median {row['wall_s']:7.2f} s of {n} ({', '.join(f'{w:.2f}' for w in walls)}){rtf}"
          f"  load {before:.2f}->{row['load_after']:.2f}", flush=True)
    return row


def make_audio(work: Path) -> dict[str, Any]:
    import numpy as np
    import soundfile as sf

    from scantalk.data.audio import load_audio

    wave = np.concatenate([load_audio(SHARED / s) for s in SPEECH])
    while wave.shape[0] < 100 * 16000:
        wave = np.concatenate([wave, wave])
    sf.write(work / "5s.wav", wave[: 5 * 16000], 16000)
    sf.write(work / "60s.wav", wave[: 60 * 16000], 16000)
    clips = work / "clips"
    clips.mkdir()
    for i in range(20):  # 20 clips of 2.0-3.9 s
        sf.write(clips / f"clip{i:02d}.wav", wave[i * 4 * 16000 : i * 4 * 16000 + 32000 + i * 1600], 16000)
    return {"batch_audio_s": sum(2.0 + i * 0.1 for i in range(20))}


def stream_difference(stream_npz: Path, offline_npz: Path, mesh: Path) -> dict[str, float]:
    """How far the stream's frames are from the offline (20 s windows) result, in mm, beside the motion."""
    import numpy as np

    from scantalk.export import read_npz
    from scantalk.geometry.io import read_mesh

    a, b = read_npz(stream_npz).vertices, read_npz(offline_npz).vertices
    rest = read_mesh(mesh).vertices.astype(np.float32)[None]
    n = min(a.shape[0], b.shape[0])
    d = np.linalg.norm(a[:n] - b[:n], axis=-1) * 1000.0
    motion = np.linalg.norm(b[:n] - rest, axis=-1) * 1000.0
    return {"max_mm": float(d.max()), "mean_mm": float(d.mean()), "offline_motion_mean_mm": float(motion.mean()),
            "offline_motion_max_mm": float(motion.max())}


class Busy:
    """A CPU-bound process (a Python busy loop) for the duration of a ``with`` block."""

    def __enter__(self) -> Busy:
        self.proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        time.sleep(0.5)
        return self

    def __exit__(self, *exc: object) -> None:
        self.proc.kill()
        self.proc.wait()


def run_all(args: argparse.Namespace) -> dict[str, Any]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + env.get("PYTHONPATH", "")
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "SCANTALK_THREADS"):
        env.pop(var, None)  # the automatic thread choice is part of what is measured
    work = Path(tempfile.mkdtemp(prefix="scantalk-bench-"))
    warm_cache = work / "cache"
    env["SCANTALK_CACHE_DIR"] = str(warm_cache)
    info = make_audio(work)
    host_before = host_gflops()
    n, n_long = args.repeats, args.repeats_long
    only = set(args.only.split(",")) if args.only else None
    want = lambda key: only is None or key in only
    rows: list[dict[str, Any]] = []
    anim5 = [*SCANTALK, "animate", str(FLAME), str(work / "5s.wav"), "-o", str(work / "out.npz"), "--overwrite", "--json"]
    try:
        if want("import"):
            rows.append(repeat("import", [[sys.executable, "-c", "import scantalk"]], env, work, n))
        if want("help"):
            rows.append(repeat("help", [[*SCANTALK, "--help"]], env, work, n))
        if want("readme_cold"):
            readme = [[*SCANTALK, "head", "face.ply", "--overwrite"],
                      [*SCANTALK, "animate", "face.ply", "--text", README_TEXT, "-o", "talk.mp4", "--overwrite", "--json"]]
            rows.append(repeat("readme_cold", readme, env, work, n, fresh_cache=True))
        if want("animate_5s_cold"):
            rows.append(repeat("animate_5s_cold", [anim5], env, work, n, fresh_cache=True, audio_s=5.0))
        timed_rusage(anim5, env, work)  # fills the warm cache (Whisper conversion and FLAME's operators)
        if want("animate_5s_warm"):
            rows.append(repeat("animate_5s_warm", [anim5], env, work, n, audio_s=5.0))
        if want("animate_5s_warm_torch"):  # the other engine on the same job (the engine="auto" rule's evidence)
            rows.append(repeat("animate_5s_warm_torch", [anim5 + ["--engine", "torch"]], env, work, n, audio_s=5.0))
        if want("animate_60s_warm"):
            cmd = [*SCANTALK, "animate", str(FLAME), str(work / "60s.wav"), "-o", str(work / "out60.npz"),
                   "--overwrite", "--json"]
            rows.append(repeat("animate_60s_warm", [cmd], env, work, n, audio_s=60.0))
        if want("animate_60s_warm_numpy"):
            cmd = [*SCANTALK, "animate", str(FLAME), str(work / "60s.wav"), "-o", str(work / "out60_np.npz"),
                   "--overwrite", "--json", "--engine", "numpy"]
            rows.append(repeat("animate_60s_warm_numpy", [cmd], env, work, n, audio_s=60.0))
        if want("batch_20"):
            out = work / "batch_out"
            out.mkdir()
            cmd = [*SCANTALK, "animate", str(FLAME), "--batch", str(work / "clips"), "-o", str(out), "--overwrite",
                   "--json"]
            rows.append(repeat("batch_20", [cmd], env, work, n_long, audio_s=info["batch_audio_s"]))
        if want("stream_60s"):
            cmd = [*SCANTALK, "stream", str(FLAME), str(work / "60s.wav"), "-o", str(work / "stream.npz"),
                   "--overwrite", "--json"]
            if args.stream_window is not None:
                cmd += ["--window", str(args.stream_window)]
            if args.lookahead is not None:
                cmd += ["--lookahead", str(args.lookahead)]
            row = repeat("stream_60s", [cmd], env, work, n_long, audio_s=60.0)
            report = row.get("report", {})
            row["window_s"], row["lookahead_s"] = report.get("window_s"), report.get("lookahead_s")
            rows.append(row)
        if want("threads"):
            for busy in (False, True):
                for threads in ("1", "2", "auto"):
                    if threads == "auto" and not busy:
                        continue
                    cmd = anim5 + ([] if threads == "auto" else ["--threads", threads])
                    name = f"threads_{threads}{'_busy' if busy else ''}"
                    if busy:
                        with Busy():
                            row = repeat(name, [cmd], env, work, args.repeats_threads, audio_s=5.0)
                    else:
                        row = repeat(name, [cmd], env, work, args.repeats_threads, audio_s=5.0)
                    row["busy"] = busy
                    rows.append(row)
        # after every timed case: reading two 60 s animations grows this process by hundreds of MB, and a
        # child forked later would report that as its own peak RSS (Linux carries the RSS over fork + exec)
        stream = next((r for r in rows if r["case"] == "stream_60s"), None)
        if stream is not None and (work / "out60.npz").is_file():
            stream["vs_offline"] = stream_difference(work / "stream.npz", work / "out60.npz", FLAME)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    for r in rows:
        if r["case"] in TARGETS:
            text, ok = TARGETS[r["case"]]
            r["target"], r["met"] = text, bool(ok(r))
    return {
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "cores": len(os.sched_getaffinity(0)), "cpu": _cpu_name(), "rows": rows,
        "host_gflops": {"before": host_before, "after": host_gflops()},
    }


def host_gflops(size: int = 1024, repeats: int = 7) -> float:
    """The host's single-thread float32 GEMM rate now (GFLOP/s, best of ``repeats``): a shared host
    that is slower during a run makes every row slower, and this says by how much."""
    import numpy as np
    from threadpoolctl import threadpool_limits

    a = np.random.default_rng(0).standard_normal((size, size)).astype(np.float32)
    best = float("inf")
    with threadpool_limits(limits=1, user_api="blas"):
        for _ in range(repeats):
            t0 = time.perf_counter()
            a @ a
            best = min(best, time.perf_counter() - t0)
    return 2.0 * size**3 / best / 1e9


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


LABELS = {
    "import": "`import scantalk`",
    "help": "`scantalk --help`",
    "readme_cold": "README first command (head + animate --text -> mp4), cold cache",
    "animate_5s_cold": "`animate FLAME_sample.ply 5s.wav -o out.npz`, cold cache",
    "animate_5s_warm": "`animate FLAME_sample.ply 5s.wav -o out.npz`, warm",
    "animate_5s_warm_torch": "`animate FLAME_sample.ply 5s.wav -o out.npz --engine torch`, warm",
    "animate_60s_warm": "`animate FLAME_sample.ply 60s.wav -o out.npz`, warm",
    "animate_60s_warm_numpy": "`animate FLAME_sample.ply 60s.wav -o out.npz --engine numpy`, warm",
    "batch_20": "`animate FLAME_sample.ply --batch clips/` (20 clips), warm",
    "stream_60s": "`stream FLAME_sample.ply 60s.wav` (real-time input), warm",
    "threads_1": "5 s warm, `--threads 1`",
    "threads_2": "5 s warm, `--threads 2`",
    "threads_1_busy": "5 s warm, `--threads 1`, beside a busy process",
    "threads_2_busy": "5 s warm, `--threads 2`, beside a busy process",
    "threads_auto_busy": "5 s warm, automatic threads, beside a busy process",
}


def _host_line(doc: dict[str, Any]) -> str:
    h = doc.get("host_gflops")
    if not h:
        return ""
    return (f" Host speed (single-thread float32 GEMM): {h['before']:.0f} GFLOP/s at the start, {h['after']:.0f} at "
            "the end; a shared host runs everything slower when it is slower.")


def _encoder_window(row: dict[str, Any]) -> str:
    """The stream's encoder window, past context and blend, as the run reported them."""
    rep = row.get("report", {})
    e = rep.get("encoder_window_s")
    out = f", audio-encoder window {e:g} s" if e else ""
    if rep.get("context_s"):
        out += f", {rep['context_s']:g} s of past context"
    if rep.get("blend"):
        out += f", {rep['blend']} cross-fades"
    return out


def _threads(row: dict[str, Any]) -> str:
    """The threads column: intra-op threads, and the decoder's frame workers where the run reported them."""
    threads = row.get("threads") or row.get("report", {}).get("threads")
    workers = row.get("frame_workers") or row.get("report", {}).get("frame_workers")
    if threads is None:
        return "-"
    return f"{threads} / {workers}" if workers else str(threads)


def markdown(doc: dict[str, Any]) -> str:
    """The README table (and the streaming and thread lines) from the benchmark's JSON."""
    rows = doc["rows"]
    out = [
        f"Measured {doc['date']} on {doc['cores']} cores ({doc['cpu']}), shared with other jobs: the load average "
        "column is what the machine carried (1-minute average before -> after the case). Whole processes, "
        "spawn to exit; median of the runs listed." + _host_line(doc),
        "",
        "| command | runs | wall s (each run) | x real time | CPU s | peak RSS | engine | threads / frame workers "
        "| load | target |",
        "|---|---:|---:|---:|---:|---:|---|---:|---:|---|",
    ]
    for r in rows:
        target = "" if "target" not in r else f"{r['target']}: {'met' if r['met'] else 'missed'}"
        rtf = f"{r['rtf']:.2f}" if "rtf" in r else "-"
        each = ", ".join(f"{w:.2f}" for w in r["wall_all_s"])
        again = f" (re-run {r['measured']})" if r.get("measured", doc["date"]) != doc["date"] else ""
        out.append(
            f"| {LABELS.get(r['case'], r['case'])}{again} | {r['runs']} | {r['wall_s']:.2f} ({each}) | {rtf} | "
            f"{r['cpu_s']:.2f} | {r['peak_rss_mb']:.0f} MB | {r.get('engine') or '-'} | {_threads(r)} | "
            f"{r['load_before']:.1f} -> {r['load_after']:.1f} | {target} |"
        )
    stream = next((r for r in rows if r["case"] == "stream_60s"), None)
    if stream and "latency_s" in stream.get("report", {}):
        lat = stream["report"]["latency_s"]
        la = stream["lookahead_s"]
        beyond = lat["max"] - la
        out += ["", (
            f"Streaming (60 s of speech read in real time, window {stream['window_s']:g} s, look-ahead {la:g} s"
            f"{_encoder_window(stream)}): "
            f"latency audio -> frame mean {lat['mean']:.2f} s, p95 {lat['p95']:.2f} s, max {lat['max']:.2f} s, i.e. "
            f"{beyond:.2f} s beyond the look-ahead (target <= 0.5 s: {'met' if beyond <= 0.5 else 'missed'}); "
            f"compute {stream['report'].get('compute_s', float('nan')):.1f} s for 60 s of audio; mean latency of the "
            f"first 10 s {lat.get('first_10s_mean', float('nan')):.2f} s, of the last 10 s "
            f"{lat.get('last_10s_mean', float('nan')):.2f} s "
            f"({'sustained real time' if lat.get('last_10s_mean', 1e9) <= lat.get('first_10s_mean', 0) + 0.5 else 'falling behind: not real time'})."
        )]
        if "vs_offline" in stream:
            d = stream["vs_offline"]
            out[-1] += (f" Difference from the offline result (20 s windows): mean {d['mean_mm']:.3f} mm, max "
                        f"{d['max_mm']:.3f} mm, beside an offline motion of mean {d['offline_motion_mean_mm']:.3f} mm, "
                        f"max {d['offline_motion_max_mm']:.3f} mm from the neutral face.")
    th = {r["case"]: r for r in rows if r["case"].startswith("threads_")}
    lines = []
    for busy in ("", "_busy"):
        one, two = th.get(f"threads_1{busy}"), th.get(f"threads_2{busy}")
        if one and two:
            ratio = two["wall_s"] / one["wall_s"]
            lines.append(f"{'beside a busy process' if busy else 'alone'}: 2 threads / 1 thread = {ratio:.2f} "
                         f"(rule: at most 1.10: {'met' if ratio <= 1.10 else 'missed'})")
    auto = th.get("threads_auto_busy")
    one = th.get("threads_1_busy")
    if auto and one:
        ratio = auto["wall_s"] / one["wall_s"]
        lines.append(f"automatic choice beside a busy process / 1 thread = {ratio:.2f} "
                     f"(rule: never more than 1.10: {'met' if ratio <= 1.10 else 'missed'})")
    if lines:
        out += ["", "Threads (warm 5 s case): " + "; ".join(lines) + "."]
    return "\n".join(out)


def merge_rows(saved: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """``saved`` with the rows of ``new`` in place of (or after) the rows of the same case; the replaced
    rows carry their own ``measured`` date, shown in the table."""
    fresh = {r["case"]: {**r, "measured": new["date"]} for r in new["rows"]}
    rows = [fresh.pop(r["case"], r) for r in saved["rows"]]
    return {**saved, "rows": rows + list(fresh.values())}


def update_readme(table: str, readme: Path = ROOT / "README.md") -> None:
    text = readme.read_text()
    if MARK_START not in text or MARK_END not in text:
        raise SystemExit(f"{readme}: no {MARK_START} ... {MARK_END} markers")
    a = text.index(MARK_START) + len(MARK_START)
    b = text.index(MARK_END)
    readme.write_text(text[:a] + "\n" + table + "\n" + text[b:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--markdown", type=Path, default=None, help="print the README table of this JSON and exit")
    ap.add_argument("--update-readme", action="store_true", help="with --markdown: replace the README's table")
    ap.add_argument("--repeats", type=int, default=3, help="runs per case (median; default 3)")
    ap.add_argument("--repeats-long", type=int, default=1, help="runs of the batch and stream cases (default 1)")
    ap.add_argument("--repeats-threads", type=int, default=2, help="runs of each thread case (default 2)")
    ap.add_argument("--merge", type=Path, default=None,
                    help="with --only: replace those cases' rows in this saved JSON (each keeps its own date)")
    ap.add_argument("--only", default=None, help=f"comma-separated cases ({', '.join(LABELS)}; threads = all thread cases)")
    ap.add_argument("--stream-window", type=float, default=None, help="stream window in seconds (default: the CLI's)")
    ap.add_argument("--lookahead", type=float, default=None, help="stream look-ahead in seconds (default: the CLI's)")
    args = ap.parse_args()
    if args.markdown:
        table = markdown(json.loads(args.markdown.read_text()))
        print(table)
        if args.update_readme:
            update_readme(table)
        return 0
    if not SHARED.exists():
        print(f"needs {SHARED} (the FLAME mesh and LibriSpeech audio); skipping", file=sys.stderr)
        return 0
    doc = run_all(args)
    for r in doc["rows"]:
        r.pop("stdout", None)
    if args.merge:
        doc = merge_rows(json.loads(args.merge.read_text()), doc)
    if args.json:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from _common import save_json

        save_json(args.json, doc)
    print(markdown(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
