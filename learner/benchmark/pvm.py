"""The benchmark of pre-trained vision models (PVMs) for control: behaviour cloning on frozen tokens, task by task,
the revisit paper's protocol (after R3M and VC-1) on precontrol's eight tasks.

    precontrol-bench-pvm [--tasks FrankaReach,...] [--encoders default,random,dinov2-vits14,PATH]
        [--poolings map,cls,mean] [--seeds 0,1,2] [--demos 25] [--episodes 25] [--eval-every 4000] [--out DIR]
        [--jobs 2 --workers 1]

For each task: 25 successful scripted-expert episodes recorded to MCAP (learner.benchmark.demos); each encoder's
tokens of their frames, encoded once and cached (learner.benchmark.features); then one run per (encoder,
pooling, seed): 20,000 Adam steps of a [512, 256, 128] MLP on the pooled frozen tokens (learner.benchmark.bc),
evaluated in closed loop at every eval_every steps on the same seeded episodes (learner.benchmark.closed_loop);
the best checkpoint counts. Into --out go a markdown table (task x encoder x pooling, mean +- sd over seeds, with
the average), a JSON of every run, a bar chart and per-task learning curves (PNG), and each run's best policy
(cells/.../seed<k>.safetensors with its .json), which `precontrol-bundle export-bc` packs for the policy node.
Finished runs are skipped when the command is run again, so a stopped table resumes, and a new encoder adds its
row without re-running the others. With --jobs N the runs go to N processes side by side (run_in_jobs).
"""

import argparse
import fcntl
import functools
import json
import math
import multiprocessing
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import matplotlib

# Before torch loads OpenMP: spinning threads would steal the sim workers' cores (deploy/env.sh sets the same).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import save_file  # noqa: E402
from tqdm import tqdm  # noqa: E402

from learner.benchmark.bc import BCConfig, BCData, BCPolicy, PolicyShape, history_index, train_bc  # noqa: E402
from learner.benchmark.closed_loop import ClosedLoopEvaluator, EvalSettings, wilson_interval  # noqa: E402
from learner.benchmark.demos import DemoSet, DemoSpec, ensure_demos, load_demos  # noqa: E402
from learner.benchmark.features import (  # noqa: E402
    NamedEncoder,
    bag_digest,
    cached_tokens,
    encoder_name,
    load_named_encoder,
)
from learner.config_cli import add_config_arguments  # noqa: E402
from learner.metrics import format_duration, save_figure  # noqa: E402
from learner.vision.pooling import POOLINGS  # noqa: E402
from sim import TASKS, is_metaworld  # noqa: E402
from sim.config import METAWORLD_BENCHMARK_TASKS, METAWORLD_PREFIX  # noqa: E402

RESULT_FORMAT = 1
"""Bumped when a run's result file changes meaning; runs of other formats are run again."""


@dataclass(frozen=True)
class PVMBenchConfig:
    """One table: which runs, and the protocol every run follows."""

    tasks: tuple[str, ...] = TASKS
    """Tasks (rows): precontrol's (sim.TASKS) or Meta-World's (metaworld/<task>, e.g. metaworld/drawer-open-v3)."""
    encoders: tuple[str, ...] = ("default", "random")
    """load_encoder sources: "default" (the shipped MAE), "slotmim" (the shipped SlotMIM), "random", "dinov2-vits14",
    or a checkpoint path."""
    poolings: tuple[str, ...] = ("map", "cls")
    """Of learner.vision.pooling.POOLINGS: map, cls, mean."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """One run per seed (the network's init and the mini-batches)."""
    demos: int = 25
    """Successful expert episodes per task."""
    eval_every: int = 4000
    """BC steps between evaluated checkpoints (the protocol: 1000; 4000 gives 5 checkpoints of 20,000 steps)."""
    render_size: int = 64
    """Camera frames' side in px (demonstrations and evaluation); the encoder resizes them to its input."""
    bc: BCConfig = field(default_factory=BCConfig)
    """The BC training of each run."""
    evaluation: EvalSettings = field(default_factory=EvalSettings)
    """How each checkpoint is evaluated."""
    jobs: int = 1
    """Processes that run the table's runs side by side, one torch thread each (not part of the protocol: a run's
    result does not depend on it). On a 2-core machine, 2 jobs with 1 sim worker each keep both cores busy while
    one job renders and the other encodes or trains."""

    def __post_init__(self):
        unknown = [t for t in self.tasks if t not in TASKS and not is_metaworld(t)]
        if unknown:
            raise ValueError(f"unknown tasks {unknown}; known: {list(TASKS)} and metaworld/<task>")
        bad = [p for p in self.poolings if p not in POOLINGS]
        if bad:
            raise ValueError(f"unknown poolings {bad}; known: {list(POOLINGS)}")
        if self.render_size <= 0:
            raise ValueError(f"render_size must be positive, got {self.render_size}")
        if not 0 < self.eval_every <= self.bc.steps:
            raise ValueError(f"eval_every must be in 1..steps={self.bc.steps}, got {self.eval_every}")
        if self.jobs < 1:
            raise ValueError(f"jobs must be at least 1, got {self.jobs}")

    @property
    def eval_steps(self) -> list[int]:
        steps = list(range(self.eval_every, self.bc.steps + 1, self.eval_every))
        return steps if steps[-1] == self.bc.steps else [*steps, self.bc.steps]

    def protocol(self) -> dict:
        """What a run's result depends on besides its cell (task, encoder, pooling, seed), as JSON reads it
        back (tuples as lists), so that it compares equal to a stored one. Settings added after runs were
        stored (render_size, bc.history) appear only where they differ from their default, so those runs
        still count. The sim worker count is left out: the envs are seeded one by one, so it changes no result."""
        bc = asdict(self.bc)
        if bc["history"] == BCConfig.history:
            del bc["history"]
        protocol = {
            "format": RESULT_FORMAT,
            "demos": self.demos,
            "eval_steps": self.eval_steps,
            "bc": bc,
            "evaluation": _evaluation_protocol(asdict(self.evaluation)),
        }
        if self.render_size != PVMBenchConfig.render_size:
            protocol["render_size"] = self.render_size
        return _as_json(protocol)


def _as_json(value):
    return json.loads(json.dumps(value))


def _evaluation_protocol(evaluation: dict) -> dict:
    """EvalSettings as a protocol compares it: without num_workers, which runs stored before it was left out
    still carry."""
    return {k: v for k, v in evaluation.items() if k != "num_workers"}


@dataclass(frozen=True)
class Cell:
    task: str
    encoder: str
    pooling: str
    seed: int

    def path(self, out: Path, folder: str = "cells", suffix: str = ".json") -> Path:
        """The run's result file under out/cells (or its file of another kind under out/<folder>)."""
        return out / folder / self.task / self.encoder / self.pooling / f"seed{self.seed}{suffix}"


class Costs:
    """Wall seconds per phase of the table: demos, encoding, BC training, evaluation."""

    def __init__(self):
        self.seconds = {"demos": 0.0, "encoding": 0.0, "bc": 0.0, "evaluation": 0.0, "other": 0.0}

    def add(self, phase: str, seconds: float) -> None:
        self.seconds[phase] += seconds


def run_table(cfg: PVMBenchConfig, out: Path, log=print) -> dict:
    """Every pending run of the table (in cfg.jobs processes), then the table's files. -> the results JSON."""
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    cells = table_cells(cfg)
    pending = [c for c in cells if not finished(c.path(out), cfg, c)]
    log(f"[pvm] {len(cells)} runs, {len(cells) - len(pending)} already finished; {len(pending)} to run -> {out}")
    if cfg.jobs == 1 or not pending:
        progress = tqdm(total=len(pending), unit="run", desc="pvm", dynamic_ncols=True, mininterval=5)
        costs = run_cells(cfg, out, cells, pending, log, on_finished=lambda cell: _advance(progress, cell))
        progress.close()
    else:
        costs = run_in_jobs(cfg, out, cells, pending, log)
    total = time.perf_counter() - started
    costs.add("other", max(0.0, total - sum(costs.seconds.values())))
    results = collect(cells, cfg, out)
    results["this_invocation"] = {
        "runs": len(pending),
        "jobs": cfg.jobs,
        "wall_seconds": round(total, 1),
        "seconds_by_phase": {k: round(v, 1) for k, v in costs.seconds.items()},
    }
    write_outputs(results, cfg, out)
    log(f"[pvm] {len(pending)} runs in {format_duration(total)}: table -> {out / 'table.md'}")
    return results


def report(cfg: PVMBenchConfig, out: Path) -> dict:
    """The table's files from the runs finished so far, running none. -> the results JSON."""
    cells = table_cells(cfg)
    results = collect(cells, cfg, out)
    results["this_invocation"] = {"runs": 0, "pending": len(cells) - len(results["runs"])}
    write_outputs(results, cfg, out)
    return results


def table_cells(cfg: PVMBenchConfig) -> list[Cell]:
    """Every run of the table: task x encoder x pooling x seed."""
    return [
        Cell(t, encoder_name(e), p, s) for t in cfg.tasks for e in cfg.encoders for p in cfg.poolings for s in cfg.seeds
    ]


def _advance(progress: tqdm, cell: Cell) -> None:
    progress.update(1)
    progress.set_postfix_str(f"{cell.task} {cell.encoder} {cell.pooling} s{cell.seed}")


@contextmanager
def task_lock(out: Path, task: str) -> Iterator[None]:
    """Held while a task's demonstrations are recorded and its tokens encoded, so that jobs (or two commands on one
    --out) that reach a task together record and encode it once; the later one then reads the caches."""
    path = out / "locks" / f"{task.replace('/', '-')}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)  # released when the file closes, and by the kernel if the process dies
        yield


def run_cells(
    cfg: PVMBenchConfig,
    out: Path,
    cells: list[Cell],
    pending: list[Cell],
    log,
    on_finished: Callable[[Cell], None] = lambda cell: None,
    claim: Callable[[Cell], bool] = lambda cell: True,
    first_task: int = 0,
) -> Costs:
    """The pending runs, task by task from tasks[first_task] on (round to the start), each run only where
    claim(cell) says this process takes it; the table's files after each run. -> this process's costs."""
    costs = Costs()
    named: dict[str, NamedEncoder] = {}
    sources = {encoder_name(e): e for e in cfg.encoders}
    tasks = list(cfg.tasks[first_task:] + cfg.tasks[:first_task])
    for task in tasks:
        task_pending = [c for c in pending if c.task == task]
        if not task_pending:
            continue
        tokens: dict[str, torch.Tensor] = {}
        evaluators: dict[str, ClosedLoopEvaluator] = {}
        prepared: tuple[DemoSet, str] | None = None  # the task's demonstrations and their bag's digest
        try:
            # Seed by seed across the columns, so that a stopped table has every column of a task at one seed
            # before any column has three.
            for cell in sorted(task_pending, key=lambda c: cfg.seeds.index(c.seed)):
                if not claim(cell):
                    continue
                source = sources[cell.encoder]
                if prepared is None:
                    t0 = time.perf_counter()
                    with task_lock(out, task):
                        prepared = _task_demos(cfg, out, task, log)
                    costs.add("demos", time.perf_counter() - t0)
                demos, digest = prepared
                if source not in tokens:
                    t0 = time.perf_counter()
                    if source not in named:
                        named[source] = load_named_encoder(source)
                    with task_lock(out, task):
                        tokens[source] = cached_tokens(
                            out / "features", named[source], task, demos.frames, digest, log=log
                        )
                    costs.add("encoding", time.perf_counter() - t0)
                    evaluators[source] = ClosedLoopEvaluator(
                        task, named[source].encoder, cfg.evaluation, demos.frames.shape[1]
                    )
                result = run_cell(cell, cfg, named[source], demos, tokens[source], evaluators[source], out, log)
                costs.add("bc", result["train_seconds"])
                costs.add("evaluation", result["eval_seconds"])
                write_outputs(collect(cells, cfg, out), cfg, out)  # a stopped table keeps what it finished
                on_finished(cell)
        finally:
            for evaluator in evaluators.values():
                evaluator.close()
    return costs


def _task_demos(cfg: PVMBenchConfig, out: Path, task: str, log) -> tuple[DemoSet, str]:
    """A task's demonstrations, recorded once (learner.benchmark.demos), and the digest of their bag."""
    spec = DemoSpec(task, successes=cfg.demos, image_size=cfg.render_size)
    # Frames of another size are another data set: beside the default's, not over it.
    demos_root = out / ("demos" if cfg.render_size == PVMBenchConfig.render_size else f"demos-{cfg.render_size}px")
    bag_dir = ensure_demos(spec, demos_root, log=log)
    return load_demos(bag_dir), bag_digest(bag_dir)


def run_in_jobs(cfg: PVMBenchConfig, out: Path, cells: list[Cell], pending: list[Cell], log) -> Costs:
    """The pending runs in cfg.jobs processes, one torch thread each. Each job starts at its own share of the
    tasks (so that the jobs record and encode different tasks at first) and goes round all of them; a job takes a
    run by creating its claim file, so every run is made once. The parent shows the progress, with an ETA, by the
    runs' result files. A job that fails makes the table fail (exit non-zero) once the others have finished; the
    runs finished by then are kept."""
    claims = out / "claims"
    shutil.rmtree(claims, ignore_errors=True)  # the claims of a stopped invocation: their runs did not finish
    costs_dir = out / "job-costs"
    shutil.rmtree(costs_dir, ignore_errors=True)
    context = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked torch threads or sim state
    processes = []
    threads = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"  # what each job's OpenMP reads as it starts; this process's is restored
    try:
        for k in range(cfg.jobs):
            first_task = k * len(cfg.tasks) // cfg.jobs
            process = context.Process(
                target=_job_main, args=(cfg, out, cells, pending, k, first_task), name=f"pvm-job-{k}", daemon=False
            )
            process.start()
            processes.append(process)
    finally:
        if threads is None:
            del os.environ["OMP_NUM_THREADS"]
        else:
            os.environ["OMP_NUM_THREADS"] = threads
    progress = tqdm(total=len(pending), unit="run", desc=f"pvm ({cfg.jobs} jobs)", dynamic_ncols=True, mininterval=5)
    try:
        while any(p.is_alive() for p in processes):
            for p in processes:
                p.join(timeout=5 / len(processes))
            done = sum(finished(c.path(out), cfg, c) for c in pending)
            progress.update(done - progress.n)
    finally:
        for p in processes:
            if p.is_alive():  # the parent was stopped (Ctrl-C): stop its jobs too
                p.terminate()
                p.join()
        progress.close()
    costs = Costs()
    for path in sorted(costs_dir.glob("job*.json")):
        for phase, seconds in json.loads(path.read_text()).items():
            costs.add(phase, seconds)
    failed = [f"{p.name} (exit {p.exitcode})" for p in processes if p.exitcode != 0]
    if failed:
        raise RuntimeError(f"table jobs failed: {', '.join(failed)}; their runs are left pending, see the log above")
    return costs


def _job_main(cfg: PVMBenchConfig, out: Path, cells: list[Cell], pending: list[Cell], index: int, first_task: int):
    """One job of run_in_jobs, in its own process."""
    torch.set_num_threads(1)

    def claim(cell: Cell) -> bool:
        path = cell.path(out, "claims", suffix="")
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return False
        return True

    def log(line: str) -> None:
        tqdm.write(f"[job {index}] {line}")
        sys.stdout.flush()  # a job's stdout is block-buffered when it goes to a file: its lines come as they happen

    costs = run_cells(cfg, out, cells, pending, log, claim=claim, first_task=first_task)
    path = out / "job-costs" / f"job{index}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(costs.seconds))


def finished(path: Path, cfg: PVMBenchConfig, cell: Cell) -> bool:
    if not path.is_file():
        return False
    stored = json.loads(path.read_text())
    protocol = stored.get("protocol")
    if isinstance(protocol, dict) and isinstance(protocol.get("evaluation"), dict):
        protocol = {**protocol, "evaluation": _evaluation_protocol(protocol["evaluation"])}
    return protocol == cfg.protocol() and stored.get("cell") == asdict(cell)


def run_cell(
    cell: Cell,
    cfg: PVMBenchConfig,
    encoder: NamedEncoder,
    demos,
    tokens: torch.Tensor,
    evaluator: ClosedLoopEvaluator,
    out: Path,
    log,
) -> dict:
    """One run: BC training with evaluations, then its result and best policy written under cells/."""
    torch.manual_seed(cell.seed)
    proprio = torch.from_numpy(demos.joints) if cfg.bc.proprio else None
    shape = PolicyShape(
        pooling=cell.pooling,
        embed_dim=encoder.encoder.embed_dim,
        action_dim=demos.actions.shape[1],
        proprio_dim=0 if proprio is None else proprio.shape[1],
        hidden_sizes=cfg.bc.hidden_sizes,
        map_heads=cfg.bc.map_heads,
        history=cfg.bc.history,
    )
    policy = BCPolicy(shape, encoder.encoder.final_norm_state())
    history = history_index(demos.episode_lengths, cfg.bc.history) if cfg.bc.history > 1 else None
    data = BCData(tokens, torch.from_numpy(demos.actions), proprio, history)
    evaluations: list[dict] = []

    def evaluate(step: int, p: BCPolicy) -> float:
        r = evaluator(p)
        successes = round(r.success_rate * r.num_episodes)
        low, high = wilson_interval(successes, r.num_episodes)
        evaluations.append(
            {
                "step": step,
                "episodes": r.num_episodes,
                "successes": successes,
                "ci95": [round(low, 3), round(high, 3)],
                "mean_length": round(r.mean_length, 1),
                "env_steps": r.env_steps,
            }
        )
        return r.success_rate

    name = f"{cell.task} {cell.encoder} {cell.pooling} seed {cell.seed}"
    trained = train_bc(
        policy, data, cfg.bc, cfg.eval_steps, evaluate, cell.seed, log=lambda s: log(f"[pvm] {name}: {s}")
    )
    best = next(e for e in evaluations if e["step"] == trained["best_step"])
    result = {
        "cell": asdict(cell),
        "protocol": cfg.protocol(),
        "encoder_sha256": encoder.sha256,
        "demonstrations": {"episodes": len(demos.episode_lengths), "attempts": demos.attempts, "steps": len(tokens)},
        "best_step": trained["best_step"],
        "best_success": trained["best_success"],
        "best_ci95": best["ci95"],
        "final_success": trained["curve"][-1]["success"],
        "curve": [dict(c, **e) for c, e in zip(trained["curve"], evaluations, strict=True)],
        "train_seconds": trained["train_seconds"],
        "eval_seconds": trained["eval_seconds"],
        "policy_shape": asdict(shape),
    }
    path = cell.path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in policy.state_dict().items()}, str(path.with_suffix(".safetensors")))
    _replace(path, lambda tmp: tmp.write_text(json.dumps(result, indent=1)))  # the result last: its policy is beside it
    log(
        f"[pvm] {name}: best success {result['best_success']:.2f} at step {result['best_step']} "
        f"(95% CI {best['ci95'][0]:.2f}-{best['ci95'][1]:.2f}), BC {trained['train_seconds']:.0f} s, "
        f"evaluation {trained['eval_seconds']:.0f} s"
    )
    return result


def collect(cells: list[Cell], cfg: PVMBenchConfig, out: Path) -> dict:
    """Every finished run's result, and per (task, encoder, pooling) the mean and sd over seeds."""
    runs = [json.loads(c.path(out).read_text()) for c in cells if finished(c.path(out), cfg, c)]
    groups: dict[tuple[str, str, str], list[float]] = {}
    for r in runs:
        c = r["cell"]
        groups.setdefault((c["task"], c["encoder"], c["pooling"]), []).append(r["best_success"])
    summary = [
        {
            "task": t,
            "encoder": e,
            "pooling": p,
            "seeds": len(v),
            "mean": float(np.mean(v)),
            "sd": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0,
            "values": v,
        }
        for (t, e, p), v in groups.items()
    ]
    return {"config": json.loads(json.dumps(asdict(cfg))), "runs": runs, "summary": summary}


def write_outputs(results: dict, cfg: PVMBenchConfig, out: Path) -> None:
    """The table's files, each replaced whole: jobs write them after each of their runs, and a reader (or a
    kill) meets the old file or the new one."""
    _replace(out / "results.json", lambda tmp: tmp.write_text(json.dumps(results, indent=1)))
    _replace(out / "table.md", lambda tmp: tmp.write_text(markdown_table(results, cfg)))
    _replace(out / "success.png", lambda tmp: bar_chart(results, cfg, tmp))
    curves_dir = out / "curves"
    curves_dir.mkdir(exist_ok=True)
    for task in cfg.tasks:
        path = curves_dir / f"{task.replace('/', '-')}.png"  # metaworld/<task>: a file
        _replace(path, functools.partial(learning_curves, results, task))


def _replace(path: Path, write: Callable[[Path], object]) -> None:
    """write(tmp) makes the file beside `path` under a name of this process (same suffix, for matplotlib), and
    it then replaces `path` in one step, if it was written."""
    tmp = path.with_name(f".{path.stem}.{os.getpid()}{path.suffix}")
    write(tmp)
    if tmp.exists():
        tmp.replace(path)


def columns(cfg: PVMBenchConfig) -> list[tuple[str, str]]:
    return [(encoder_name(e), p) for e in cfg.encoders for p in cfg.poolings]


def markdown_table(results: dict, cfg: PVMBenchConfig) -> str:
    """Success % (best checkpoint, mean +- sd over seeds) per task and (encoder, pooling), and the average over
    tasks (of the per-task means; only where every task has a figure)."""
    cells = {(s["task"], s["encoder"], s["pooling"]): s for s in results["summary"]}
    cols = columns(cfg)
    lines = [
        "| task | " + " | ".join(f"{e} {p}" for e, p in cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for task in cfg.tasks:
        row = []
        for e, p in cols:
            s = cells.get((task, e, p))
            row.append("—" if s is None else f"{100 * s['mean']:.0f} ± {100 * s['sd']:.0f} ({s['seeds']})")
        lines.append(f"| {task} | " + " | ".join(row) + " |")
    averages = []
    for e, p in cols:
        means = [cells[(t, e, p)]["mean"] for t in cfg.tasks if (t, e, p) in cells]
        averages.append(f"**{100 * np.mean(means):.1f}**" if len(means) == len(cfg.tasks) else "—")
    lines.append("| **average** | " + " | ".join(averages) + " |")
    protocol = cfg.protocol()
    lines += [
        "",
        f"Success % of the best checkpoint (evaluated at steps {protocol['eval_steps']}, "
        f"{cfg.evaluation.episodes} episodes each), mean ± sd over seeds (number of seeds in brackets); "
        f"{cfg.demos} demonstrations per task; BC {cfg.bc.steps} steps, batch {cfg.bc.batch_size}, "
        f"lr {cfg.bc.learning_rate}, MLP {list(cfg.bc.hidden_sizes)}, proprioception {cfg.bc.proprio}, "
        f"{cfg.bc.history} frame(s) per decision, {cfg.render_size}-px frames.",
    ]
    return "\n".join(lines) + "\n"


def bar_chart(results: dict, cfg: PVMBenchConfig, path: Path) -> None:
    cells = {(s["task"], s["encoder"], s["pooling"]): s for s in results["summary"]}
    cols = columns(cfg)
    tasks = list(cfg.tasks)
    fig, ax = plt.subplots(figsize=(max(8, 1.3 * len(tasks) + 2), 4.2))
    width = 0.8 / max(1, len(cols))
    x = np.arange(len(tasks) + 1)
    for k, (e, p) in enumerate(cols):
        means = [cells[(t, e, p)]["mean"] if (t, e, p) in cells else np.nan for t in tasks]
        sds = [cells[(t, e, p)]["sd"] if (t, e, p) in cells else 0.0 for t in tasks]
        finite = [m for m in means if math.isfinite(m)]
        average = float(np.mean(finite)) if len(finite) == len(tasks) else np.nan
        heights = [*means, average]
        bars = ax.bar(
            x + (k - (len(cols) - 1) / 2) * width,
            heights,
            width,
            yerr=[*sds, 0.0],
            capsize=2,
            label=f"{e} {p}",
        )
        # Each figure written on its bar: a measured 0 has no bar to see, and it differs from a run not made yet.
        labels = [f"{100 * h:.0f}" if math.isfinite(h) else "" for h in heights]
        ax.bar_label(bars, labels=labels, fontsize=6, padding=1)
    ax.set_xticks(x, [*tasks, "average"], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("success rate (best checkpoint)")
    ax.set_ylim(0, 1.05)
    ax.set_title("Behaviour cloning on frozen encoders: mean ± sd over seeds", fontsize=9)
    ax.legend(fontsize=7, ncol=min(len(cols), 3))
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def learning_curves(results: dict, task: str, path: Path) -> None:
    """Success against BC step, one line per run of the task."""
    runs = [r for r in results["runs"] if r["cell"]["task"] == task]
    if not runs:
        return
    fig, ax = plt.subplots(figsize=(6.5, 4))
    colours: dict[str, object] = {}  # a matplotlib colour: a name or an RGB(A) tuple, as the first line drew it
    for r in sorted(runs, key=lambda r: (r["cell"]["encoder"], r["cell"]["pooling"], r["cell"]["seed"])):
        key = f"{r['cell']['encoder']} {r['cell']['pooling']}"
        line = ax.plot(
            [c["step"] for c in r["curve"]],
            [c["success"] for c in r["curve"]],
            marker=".",
            color=colours.get(key),
            alpha=0.8,
            label=None if key in colours else key,
        )
        colours.setdefault(key, line[0].get_color())
    ax.set_xlabel("BC step")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{task}: every run (one line per seed)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def expand_tasks(names: list[str]) -> list[str]:
    """The --tasks list with "metaworld" standing for the benchmark's eight Meta-World tasks
    (sim.config.METAWORLD_BENCHMARK_TASKS)."""
    tasks: list[str] = []
    for name in names:
        tasks += [METAWORLD_PREFIX + t for t in METAWORLD_BENCHMARK_TASKS] if name == "metaworld" else [name]
    return tasks


PRESETS = {
    "revisit": {"render_size": 224, "eval_every": 1000, "proprio": False, "history": 1},
    "cortexbench": {"render_size": 256, "eval_every": 1000, "proprio": True, "history": 3},
}
"""Named settings (flags given with a preset still win): the revisit paper's (224-px images, no proprioception,
one frame, a checkpoint evaluated every 1,000 steps) and CortexBench's differences from it (256-px renders,
proprioception, a history of 3 frames)."""


@dataclass(frozen=True)
class TableCommand:
    """What `precontrol-bench-pvm` was asked for."""

    config: PVMBenchConfig
    out: Path
    """The results directory."""
    report_only: bool = False
    """Write the table's files from the runs finished so far and run nothing (a look at a table still running)."""


def parse_command(argv: list[str] | None = None) -> TableCommand:
    parser = argparse.ArgumentParser(
        prog="precontrol-bench-pvm",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    defaults = PVMBenchConfig()
    for name in ("tasks", "encoders", "poolings", "seeds"):
        parser.add_argument(
            f"--{name}",
            default=",".join(map(str, getattr(defaults, name))),
            help="comma-separated" + ("; 'metaworld': the eight Meta-World tasks" if name == "tasks" else ""),
        )
    parser.add_argument("--demos", type=int, default=defaults.demos, help="successful expert episodes per task")
    parser.add_argument("--eval-every", type=int, default=defaults.eval_every, help="BC steps between evaluations")
    parser.add_argument("--render-size", type=int, default=defaults.render_size, help="camera frames' side in px")
    parser.add_argument(
        "--preset", choices=list(PRESETS), help="named settings: " + "; ".join(f"{k} {v}" for k, v in PRESETS.items())
    )
    parser.add_argument("--episodes", type=int, default=defaults.evaluation.episodes, help="episodes per evaluation")
    parser.add_argument(
        "--workers", type=int, default=defaults.evaluation.num_workers, help="sim worker processes (of each job)"
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=defaults.jobs,
        help="processes running the table's runs side by side, one torch thread each (2 cores: --jobs 2 --workers 1)",
    )
    parser.add_argument("--out", default="runs/pvm", help="results directory (a second run resumes it)")
    parser.add_argument(
        "--report-only", action="store_true", help="write the table's files from the finished runs; run nothing"
    )
    add_config_arguments(parser.add_argument_group("BC training"), BCConfig, skip=("hidden_sizes",))
    preset = parser.parse_known_args(argv)[0].preset
    if preset:
        parser.set_defaults(**PRESETS[preset])  # the preset replaces the defaults; flags given still win
    args = parser.parse_args(argv)
    bc = BCConfig(**{f.name: getattr(args, f.name) for f in fields(BCConfig) if f.name != "hidden_sizes"})
    cfg = PVMBenchConfig(
        tasks=tuple(expand_tasks(args.tasks.split(","))),
        encoders=tuple(args.encoders.split(",")),
        poolings=tuple(args.poolings.split(",")),
        seeds=tuple(int(s) for s in args.seeds.split(",")),
        demos=args.demos,
        eval_every=args.eval_every,
        render_size=args.render_size,
        bc=bc,
        evaluation=EvalSettings(episodes=args.episodes, num_workers=args.workers),
        jobs=args.jobs,
    )
    return TableCommand(cfg, Path(args.out), args.report_only)


def main(argv: list[str] | None = None) -> None:
    command = parse_command(argv)
    cfg, out = command.config, command.out
    if command.report_only:
        results = report(cfg, out)
    else:
        results = run_table(cfg, out, log=lambda line: tqdm.write(line))
    print((out / "table.md").read_text())
    print(json.dumps({"out": str(out), **results["this_invocation"], "runs_total": len(results["runs"])}))


if __name__ == "__main__":
    main()
