"""`structrl sweep SPEC`: a grid of PPO runs (methods x settings x seeds), one after another,
each followed by a held-out evaluation, resumable, with every run's small files collected for
committing.

A spec is a YAML (or JSON) file:

    name: pushcube-tuning                  # the experiment; default out_dir / data_dir derive from it
    checkpoint: runs/sft10/PushCube-v1/checkpoints/latest
    train: {total_env_steps: 50000, eval_every: 3, eval_episodes: 20}   # flags every run gets
    heldout: {episodes: 50, seed: 300000}  # `structrl eval` of each run's final checkpoint; null: none
    seeds: [0]
    grid:                                  # the cartesian product of these lists ...
      method: [gaussian, structrl]
      sigma: [0.05, 0.1, 0.2]
      ppo.actor_lr: [5.0e-6, 2.0e-5, 1.0e-4]
    arms:                                  # ... and/or explicit arms (own seeds, label, checkpoint)
      - {method: flow_sde, label: flow_sde, seeds: [0, 1, 2]}
    compare: [[structrl, gaussian]]        # pairs of arm labels the report tests against each other

Keys other than method / label / seeds / checkpoint are `structrl train` flags written with
dots and underscores (`ppo.actor_lr` is `--ppo.actor-lr`). A run's id is its arm's label (by
default the method and each setting, e.g. `structrl-sigma0.1-actor_lr2e-05`) and `-s<seed>`.
Runs go seed by seed (every arm's seed 0 first), so a sweep cut short still compares arms on
equal seeds. A run counts as finished once `<data_dir>/<run_id>/heldout.json` (or, without a
held-out evaluation, `summary.json`) exists; an unfinished run is started again with the same
command, which resumes it from its last checkpoint; a run directory records the command that
made it (sweep_command.json), and one that another command made is refused. After each run its config, evaluations,
history, summary and held-out report are copied to `<data_dir>/<run_id>/` (checkpoints stay in
`<out_dir>`), so that a finished run can be committed before the next one starts.

The report (`--report-only`, and after the runs) gives every arm's measures and, for each
`compare` pair, the two arms on the seeds both finished: Welch's t over the seeds' held-out
success (the methods' difference over training seeds) and McNemar's exact test over every
paired episode (run s of one arm and run s of the other on the same held-out env seed: whether
these trained policies differ, not whether another training seed would).
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from services.process import Stopped

ARM_KEYS = ("method", "label", "seeds", "checkpoint")
SPEC_KEYS = ("name", "checkpoint", "out_dir", "data_dir", "train", "heldout", "seeds", "grid", "arms", "compare")
RUN_FILES = ("config.json", "evals.jsonl", "history.jsonl", "summary.json")


@dataclass(frozen=True)
class Arm:
    """One setting of the sweep: a method, its train flags, its seeds and its label."""

    method: str
    flags: tuple[tuple[str, Any], ...]
    seeds: tuple[int, ...]
    label: str
    checkpoint: str


@dataclass(frozen=True)
class SweepSpec:
    name: str
    arms: tuple[Arm, ...]
    out_dir: Path
    data_dir: Path
    train: tuple[tuple[str, Any], ...] = ()
    heldout: dict | None = None
    compare: tuple[tuple[str, str], ...] = ()  # pairs of arm labels tested against each other
    spec_text: str = field(default="", repr=False)

    def runs(self) -> list[tuple[Arm, int]]:
        """(arm, seed) in execution order: seed by seed, arms in spec order."""
        seeds = sorted({s for a in self.arms for s in a.seeds})
        return [(a, s) for s in seeds for a in self.arms if s in a.seeds]


def run_id(arm: Arm, seed: int) -> str:
    return f"{arm.label}-s{seed}"


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _label(method: str, flags: dict) -> str:
    return "-".join([method, *(f"{k.rsplit('.', 1)[-1]}{_fmt(v)}" for k, v in flags.items())])


def flag_args(flags: tuple[tuple[str, Any], ...] | dict) -> list[str]:
    """`structrl train` arguments for {dotted_key: value}: `--ppo.actor-lr 2e-05`, `--flag` /
    `--no-flag` for booleans (tyro's spelling), `None` for None."""
    out: list[str] = []
    for key, value in dict(flags).items():
        flag = "--" + key.replace("_", "-")
        if isinstance(value, bool):
            parent, _, leaf = flag[2:].rpartition(".")
            out.append(flag if value else "--" + (f"{parent}." if parent else "") + "no-" + leaf)
        else:
            out += [flag, "None" if value is None else _fmt(value)]
    return out


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a sweep spec; ValueError naming the key for anything malformed."""
    path = Path(path)
    text = path.read_text()
    raw = yaml.safe_load(text)
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: a sweep spec is a mapping")
    unknown = sorted(set(raw) - set(SPEC_KEYS))
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {unknown}; known: {list(SPEC_KEYS)}")
    name = raw.get("name") or path.stem
    checkpoint = raw.get("checkpoint")
    train = raw.get("train") or {}
    if not isinstance(train, dict) or any(k in ARM_KEYS or k in ("seed", "run_id", "out_dir") for k in train):
        raise ValueError(f"{path}: train must map train flags (not {list(ARM_KEYS)}, seed, run_id, out_dir)")
    heldout = raw.get("heldout", {"episodes": 50, "seed": 300_000})
    if heldout is not None and (not isinstance(heldout, dict) or set(heldout) - {"episodes", "seed"}):
        raise ValueError(f"{path}: heldout must be null or {{episodes: N, seed: S}}")
    default_seeds = tuple(int(s) for s in raw.get("seeds", [0]))
    arms: list[Arm] = []
    grid = raw.get("grid") or {}
    if grid:
        if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
            raise ValueError(f"{path}: grid maps each key to a non-empty list of values")
        if "method" not in grid:
            raise ValueError(f"{path}: grid needs a method list")
        keys = list(grid)
        for values in itertools.product(*(grid[k] for k in keys)):
            arms.append(_arm(dict(zip(keys, values, strict=True)), default_seeds, checkpoint, path))
    for i, a in enumerate(raw.get("arms") or []):
        if not isinstance(a, dict) or "method" not in a:
            raise ValueError(f"{path}: arms[{i}] needs a method")
        arms.append(_arm(a, default_seeds, checkpoint, path))
    if not arms:
        raise ValueError(f"{path}: no runs: give a grid or arms")
    labels = [a.label for a in arms]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ValueError(f"{path}: two arms share the label(s) {dup}")
    compare = raw.get("compare") or []
    if not isinstance(compare, list) or not all(isinstance(c, list) and len(c) == 2 for c in compare):
        raise ValueError(f"{path}: compare must be a list of [label, label] pairs")
    for pair in compare:
        unknown_labels = [x for x in pair if x not in labels]
        if unknown_labels:
            raise ValueError(f"{path}: compare names {unknown_labels}, which no arm is; arms: {labels}")
    return SweepSpec(
        name=name,
        arms=tuple(arms),
        out_dir=Path(raw.get("out_dir") or f"runs/sweeps/{name}"),
        data_dir=Path(raw.get("data_dir") or f"docs/data/{name}"),
        train=tuple(train.items()),
        heldout=heldout,
        compare=tuple((str(a), str(b)) for a, b in compare),
        spec_text=text,
    )


def _arm(entry: dict, default_seeds: tuple[int, ...], checkpoint: str | None, path: Path) -> Arm:
    flags = {k: v for k, v in entry.items() if k not in ARM_KEYS}
    ckpt = entry.get("checkpoint", checkpoint)
    if not ckpt:
        raise ValueError(f"{path}: no checkpoint for method {entry['method']!r} (spec or arm key checkpoint)")
    seeds = tuple(int(s) for s in entry.get("seeds", default_seeds))
    return Arm(method=str(entry["method"]), flags=tuple(flags.items()), seeds=seeds,
               label=str(entry.get("label") or _label(str(entry["method"]), flags)), checkpoint=str(ckpt))  # fmt: skip


def finished(spec: SweepSpec, arm: Arm, seed: int) -> bool:
    d = spec.data_dir / run_id(arm, seed)
    return (d / ("heldout.json" if spec.heldout else "summary.json")).exists()


def train_command(spec: SweepSpec, arm: Arm, seed: int) -> list[str]:
    return [sys.executable, "-m", "services.cli", "train", "--checkpoint", arm.checkpoint, "--method", arm.method,
            "--seed", str(seed), "--run-id", run_id(arm, seed), "--out-dir", str(spec.out_dir),
            *flag_args(spec.train), *flag_args(arm.flags)]  # fmt: skip


def heldout_command(spec: SweepSpec, run_dir: Path) -> list[str]:
    summary = json.loads((run_dir / "summary.json").read_text())
    h = spec.heldout or {}
    return [sys.executable, "-m", "services.cli", "eval", "--checkpoint", summary["checkpoint"],
            "--episodes", str(h.get("episodes", 50)), "--seed", str(h.get("seed", 300_000)),
            "--out", str(run_dir / "heldout.json")]  # fmt: skip


def claim_run_dir(run_dir: Path, cmd: list[str]) -> None:
    """Mark `run_dir` as this train command's (its arguments in sweep_command.json), or check that
    an existing one is: a directory that another spec or an older sweep left under the same run id
    is refused (ValueError naming it), never resumed or evaluated as this spec's run."""
    marker, args = run_dir / "sweep_command.json", cmd[1:]  # not the interpreter's path
    if run_dir.exists():
        made = json.loads(marker.read_text()) if marker.exists() else None
        if made != args:
            raise ValueError(f"{run_dir} holds a run that another command made ({' '.join(made) if made else 'unknown'}"
                             f"), not {' '.join(args)}: move it away or give the spec another out_dir")  # fmt: skip
        return
    run_dir.mkdir(parents=True)
    marker.write_text(json.dumps(args))


def _run_child(cmd: list[str]) -> None:
    """Run a `structrl` command to its end. A stop signal to the sweep is passed on to the child
    (started in a session of its own, so a terminal's Ctrl-C reaches it once, through us), which
    then stops as its command does; the sweep waits for it and stops too."""
    proc = subprocess.Popen(cmd, start_new_session=True)
    try:
        rc = proc.wait()
    except Stopped as e:
        proc.send_signal(signal.SIGTERM if e.signum == signal.SIGTERM else signal.SIGINT)
        proc.wait()
        raise
    if rc != 0:
        raise RuntimeError(f"exit status {rc}: {' '.join(cmd)}")


def collect(spec: SweepSpec, run_dir: Path) -> Path:
    """Copy a run's small files (no checkpoints, no TensorBoard) to the data dir, atomically per file."""
    dest = spec.data_dir / run_dir.name
    dest.mkdir(parents=True, exist_ok=True)
    for name in (*RUN_FILES, "heldout.json"):
        src = run_dir / name
        if src.exists():
            tmp = dest / f".{name}.tmp"
            shutil.copyfile(src, tmp)
            os.replace(tmp, dest / name)
    return dest


def run_sweep(spec: SweepSpec, *, dry_run: bool = False) -> dict:
    """Every unfinished run of the spec, one after another; returns what ran and what was skipped."""
    if not dry_run:  # a dry run prints the plan and writes nothing
        spec.data_dir.mkdir(parents=True, exist_ok=True)
        (spec.data_dir / "sweep.yaml").write_text(spec.spec_text)
    done, ran = [], []
    plan = spec.runs()
    for i, (arm, seed) in enumerate(plan, 1):
        rid = run_id(arm, seed)
        if finished(spec, arm, seed):
            done.append(rid)
            continue
        print(f"== sweep {spec.name}: run {i}/{len(plan)} {rid}", flush=True)
        cmd = train_command(spec, arm, seed)
        if dry_run:
            print(" ".join(cmd))
            continue
        run_dir = spec.out_dir / rid
        claim_run_dir(run_dir, cmd)
        summary = run_dir / "summary.json"
        status = json.loads(summary.read_text()).get("status") if summary.exists() else None
        if status != "finished":
            _run_child(cmd)
        if spec.heldout:
            _run_child(heldout_command(spec, run_dir))
        collect(spec, run_dir)
        ran.append(rid)
    print(f"sweep {spec.name}: {len(ran)} run(s) done now, {len(done)} finished before; data in {spec.data_dir}")
    return {"ran": ran, "skipped": done, "data_dir": str(spec.data_dir)}


def _evals(run_dir: Path) -> list[dict]:
    """A run's evaluations by env steps, one per weight version (the last one kept)."""
    rows = [json.loads(x) for x in (run_dir / "evals.jsonl").read_text().splitlines() if x.strip()]
    by_version = {r["version"]: r for r in rows}
    return sorted(by_version.values(), key=lambda r: r["env_steps"])


def paired_against(start: dict, run: dict) -> dict | None:
    """A run's held-out evaluation against its starting checkpoint's on the same seeds (both
    `structrl eval` reports): the start's success, the seeds only the start / only the run solved,
    and McNemar's exact p. None when the two evaluated other seeds."""
    from structrl.stats import mcnemar_exact

    a = {e["seed"]: e["success_at_end"] for e in start["episodes"]}
    b = {e["seed"]: e["success_at_end"] for e in run["episodes"]}
    if set(a) != set(b):
        return None
    seeds = sorted(a)
    test = mcnemar_exact([a[k] for k in seeds], [b[k] for k in seeds])
    return {"start": start["success_at_end"], "only_start": test["only_a"], "only_run": test["only_b"], "p": test["p"]}


def _finite(test: dict) -> dict:
    """A test's figures with NaN (Welch's df when neither sample varies) as None: report.json is
    strict JSON."""
    return {k: None if isinstance(v, float) and v != v else v for k, v in test.items()}


def compare_arms(data_dir: Path, a: Arm, b: Arm) -> dict | None:
    """Arm `a` against arm `b` on the seeds both have a held-out evaluation of (see the module
    docstring): each seed's success, Welch's t over seeds (None with fewer than two seeds each) and
    McNemar's exact test over the paired episodes. None when no seed pairs up."""
    from structrl.stats import mcnemar_exact, welch_t

    def held(arm: Arm, seed: int) -> dict | None:
        path = data_dir / run_id(arm, seed) / "heldout.json"
        return json.loads(path.read_text()) if path.exists() else None

    pairs = [(s, ha, hb) for s in sorted(set(a.seeds) & set(b.seeds))
             if (ha := held(a, s)) is not None and (hb := held(b, s)) is not None]  # fmt: skip
    if not pairs:
        return None
    xa, xb = [], []
    for s, ha, hb in pairs:
        ea = {e["seed"]: e["success_at_end"] for e in ha["episodes"]}
        eb = {e["seed"]: e["success_at_end"] for e in hb["episodes"]}
        if set(ea) != set(eb):
            raise ValueError(f"seed {s}: {a.label} and {b.label} were evaluated on different episodes")
        xa += [ea[k] for k in sorted(ea)]
        xb += [eb[k] for k in sorted(ea)]
    va, vb = [h["success_at_end"] for _, h, _ in pairs], [h["success_at_end"] for _, _, h in pairs]
    test = mcnemar_exact(xa, xb)
    return {"a": a.label, "b": b.label, "seeds": [s for s, _, _ in pairs], "a_values": va, "b_values": vb,
            "difference": float(sum(va) / len(va) - sum(vb) / len(vb)),
            "welch": _finite(welch_t(va, vb)) if len(pairs) >= 2 else None,
            "episodes": {"pairs": len(xa), **test}}  # fmt: skip


def arm_report(data_dir: Path, arm: Arm, *, thresholds: tuple[float, ...] = (0.5, 0.8)) -> dict | None:
    """An arm's measures over its finished seeds: training-time curve ends, held-out success with
    its bootstrap interval over seeds, env steps to each threshold (mean and interval over the
    seeds that reached it), the noise scale at the end. None when no seed has finished."""
    from structrl.stats import binomial_se, bootstrap_ci, steps_to_threshold_ci

    runs = [data_dir / run_id(arm, s) for s in arm.seeds]
    runs = [d for d in runs if (d / "summary.json").exists() and (d / "evals.jsonl").exists()]
    if not runs:
        return None
    curves = [_evals(d) for d in runs]
    xy = [([e["env_steps"] for e in c], [e["success_at_end"] for e in c]) for c in curves]
    out: dict[str, Any] = {"label": arm.label, "method": arm.method, "flags": dict(arm.flags), "seeds": len(runs),
                           "env_steps": max(c[-1]["env_steps"] for c in curves),
                           "initial": float(sum(c[0]["success_at_end"] for c in curves) / len(curves)),
                           "final": [c[-1]["success_at_end"] for c in curves],
                           "best": [max(e["success_at_end"] for e in c) for c in curves]}  # fmt: skip
    for thr in thresholds:
        out[f"steps_to_{thr:g}"] = steps_to_threshold_ci(xy, thr)
    held = [json.loads((d / "heldout.json").read_text()) for d in runs if (d / "heldout.json").exists()]
    if held:
        vals = [h["success_at_end"] for h in held]
        mean, n = float(sum(vals) / len(vals)), len(held[0]["episodes"])
        # ci: over seeds (percentile bootstrap); se: the binomial standard error of all episodes pooled
        out["heldout"] = {"values": vals, "mean": mean, "ci": bootstrap_ci(vals), "episodes": n,
                          "se": binomial_se(mean, n * len(vals))}  # fmt: skip
        start = Path(arm.checkpoint) / "heldout.json"
        if start.exists():
            out["heldout"]["vs_start"] = [paired_against(json.loads(start.read_text()), h) for h in held]
    sig = []
    for d in runs:
        lines = (d / "history.jsonl").read_text().splitlines() if (d / "history.jsonl").exists() else []
        if lines:
            last = json.loads(lines[-1])
            sig.append({k: last[k] for k in ("sigma_pos", "sigma_rot", "sigma_grip", "sigma_mean") if k in last})
    out["sigma_end"] = sig
    return out


def report(spec: SweepSpec) -> dict:
    """Every arm's measures (see `arm_report`), printed as a table and written to
    `<data_dir>/report.json`."""
    arms = [r for a in spec.arms if (r := arm_report(spec.data_dir, a)) is not None]
    print(f"{'arm':44s} seeds  final (train evals)  held-out +- SE [95% CI over seeds]  to 50%          to 80%")
    for r in arms:
        fin = sum(r["final"]) / len(r["final"])
        h = r.get("heldout")
        held = "-"
        if h:
            ci = f" [{h['ci'][0]:.3f}, {h['ci'][1]:.3f}]" if r["seeds"] > 1 else ""
            held = f"{h['mean']:.3f} +- {h['se']:.3f}{ci}"
        cols = []
        for thr in ("0.5", "0.8"):
            s = r[f"steps_to_{thr}"]
            cols.append(f"{s['reached']}/{s['runs']} {s['mean'] / 1000:.0f}k" if s["mean"] is not None else
                        f"{s['reached']}/{s['runs']}")  # fmt: skip
        print(f"{r['label']:44s} {r['seeds']:5d}  {fin:19.3f}  {held:35s} {cols[0]:15s} {cols[1]}")
    by_label = {a.label: a for a in spec.arms}
    comparisons = [c for x, y in spec.compare if (c := compare_arms(spec.data_dir, by_label[x], by_label[y]))]
    for c in comparisons:
        w = c["welch"]
        welch = f"Welch p {w['p']:.3f}" if w else "Welch: one seed"
        ep = c["episodes"]
        print(f"{c['a']} vs {c['b']} on seeds {c['seeds']}: held-out {c['difference']:+.3f}; {welch}; "
              f"episodes only {c['a']} / only {c['b']} {ep['only_a']} / {ep['only_b']}, McNemar p {ep['p']:.3g}")
    out = {"name": spec.name, "arms": arms, "comparisons": comparisons}
    (spec.data_dir / "report.json").write_text(json.dumps(out, indent=1))
    return out
