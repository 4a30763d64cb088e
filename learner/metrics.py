"""A training run's records: metrics rows (JSONL + CSV + TensorBoard), progress lines, the learning-curve PNG and the
evaluation table."""

import csv
import gc
import json
import math
from pathlib import Path

import matplotlib
from torch.utils.tensorboard import SummaryWriter

matplotlib.use("Agg")  # runs headless: workers and CI have no display
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

TENSORBOARD_DIR = "tensorboard"
"""The folder of TensorBoard event files beside metrics.jsonl (`tensorboard --logdir` the run directory)."""


class MetricsLog:
    """Appends one row per iteration to `metrics.jsonl`, `metrics.csv` and TensorBoard event files in a folder.

    The CSV's columns are fixed by its first row (or by the header of an existing file, when a run resumes), so
    every row should carry the same keys. Every row needs `global_step` (env steps): TensorBoard's x axis, each
    other number a scalar of the same name (NaN: none this step). `start_step`: the global_step this process goes
    on from (0 for a fresh run); TensorBoard then drops what earlier processes logged into the folder after it, since
    a restarted trainer redoes those steps (metrics.jsonl keeps every row). None: TensorBoard keeps everything.
    """

    def __init__(self, run_dir: Path, start_step: int | None = None):
        self.jsonl_path = Path(run_dir) / "metrics.jsonl"
        self.csv_path = Path(run_dir) / "metrics.csv"
        self.columns: list[str] | None = None
        if self.csv_path.is_file() and self.csv_path.stat().st_size > 0:
            with self.csv_path.open() as f:
                self.columns = next(csv.reader(f))
        self.tensorboard_dir = Path(run_dir) / TENSORBOARD_DIR
        # purge_step: TensorBoard discards the events of earlier files at this step and after.
        purge_step = None if start_step is None else start_step + 1
        self.tensorboard = SummaryWriter(str(self.tensorboard_dir), purge_step=purge_step)

    def write(self, row: dict[str, float]) -> None:
        """Append `row`; NaN (a figure not measured this iteration) is written as JSON null / an empty cell."""
        if "global_step" not in row:
            raise ValueError(f"a metrics row needs 'global_step' (TensorBoard's x axis); it has {sorted(row)}")
        cleaned = {key: None if isinstance(value, float) and math.isnan(value) else value for key, value in row.items()}
        with self.jsonl_path.open("a") as f:
            f.write(json.dumps(cleaned) + "\n")
        new_file = self.columns is None
        if self.columns is None:
            self.columns = list(cleaned)
        with self.csv_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
            if new_file:
                writer.writeheader()
            writer.writerow(cleaned)
        step = int(row["global_step"])
        for key, value in cleaned.items():
            if key != "global_step" and isinstance(value, int | float) and not isinstance(value, bool):
                self.tensorboard.add_scalar(key, value, step)
        self.tensorboard.flush()  # every row on disk at once: a TensorBoard watching the run sees it, a kill loses none

    def close(self) -> None:
        self.tensorboard.close()


def read_metrics(jsonl_path: Path) -> list[dict]:
    """The rows of a metrics.jsonl file."""
    return [json.loads(line) for line in Path(jsonl_path).read_text().splitlines() if line.strip()]


def logged(value) -> bool:
    """Whether a metrics row's value is a figure: a row holds NaN (or lacks the key) where it had none that step."""
    return isinstance(value, float) and math.isfinite(value)


def save_figure(fig: Figure, path: Path, dpi: int) -> None:
    """Write `fig` as an image and close it, and free every figure closed before: at most one stays in memory."""
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    # A figure is a reference cycle that holds its pixel buffer, so only a full collection frees it: a process
    # that plots again and again (the learner, at every checkpoint) otherwise piles up tens of MiB between them.
    # `fig` itself is still referenced here and goes with the next call's collection.
    gc.collect()


def plot_learning_curve(rows: list[dict], png_path: Path, title: str) -> None:
    """Success rate and episodic return against env steps (training episodes; evaluations as markers)."""
    fig, (ax_success, ax_return) = plt.subplots(1, 2, figsize=(11, 4))
    steps = [r["global_step"] for r in rows]

    def series(key):
        points = [(s, r[key]) for s, r in zip(steps, rows, strict=True) if r.get(key) is not None]
        return [p[0] for p in points], [p[1] for p in points]

    ax_success.plot(*series("charts/success_rate"), label="training episodes")
    eval_steps, eval_success = series("eval/success_rate")
    if eval_steps:
        ax_success.plot(eval_steps, eval_success, "o-", label="evaluation (deterministic)")
    ax_success.set(xlabel="env steps", ylabel="success rate", ylim=(-0.02, 1.02), title=f"{title}: success")
    ax_success.legend(loc="lower right")
    ax_return.plot(*series("charts/episodic_return"))
    ax_return.set(xlabel="env steps", ylabel="episodic return", title=f"{title}: return")
    for ax in (ax_success, ax_return):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, png_path, dpi=100)


def write_eval_summary(run_dir: Path, rows: dict[str, dict[str, float | int | str]]) -> None:
    """Write `eval.json` and `eval.md`: one table row per evaluated policy (e.g. {"final": {...figures}})."""
    run_dir = Path(run_dir)
    (run_dir / "eval.json").write_text(json.dumps(rows, indent=2) + "\n")
    columns = list(next(iter(rows.values())))
    lines = ["| policy | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for name, figures in rows.items():
        cells = [f"{figures[c]:.3f}" if isinstance(figures[c], float) else str(figures[c]) for c in columns]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    (run_dir / "eval.md").write_text("\n".join(lines) + "\n")


def format_duration(seconds: float) -> str:
    """Seconds as 1h02m03s or 2m03s; "?" when unknown (an ETA before the first measurement)."""
    if not math.isfinite(seconds):
        return "?"
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m{secs:02d}s" if hours else f"{minutes}m{secs:02d}s"


def progress_line(
    prefix: str,
    iteration: int,
    num_iterations: int,
    global_step: int,
    total_steps: int,
    sps: float,
    row: dict[str, float],
) -> str:
    """A trainer's progress line after an update: steps, rate, ETA and the key figures of its metrics row."""
    eta = max(0, total_steps - global_step) / sps if sps > 0 else float("inf")
    return (
        f"[{prefix}] iter {iteration}/{num_iterations} | steps {global_step:,}/{total_steps:,} | {sps:,.0f} steps/s"
        f" | ETA {format_duration(eta)} | success {row['charts/success_rate']:.2f}"
        f" | return {row['charts/episodic_return']:.1f} | kl {row['losses/approx_kl']:.4f}"
    )
