"""A training run's records: metrics rows (JSONL + CSV), the learning-curve PNG and the evaluation table."""
import csv
import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # runs headless: workers and CI have no display
import matplotlib.pyplot as plt  # noqa: E402


class MetricsLog:
    """Appends one row per iteration to `metrics.jsonl` and `metrics.csv` in a run directory.

    The CSV's columns are fixed by its first row (or by the header of an existing file, when a run resumes), so
    every row should carry the same keys.
    """

    def __init__(self, run_dir: Path):
        self.jsonl_path = Path(run_dir) / "metrics.jsonl"
        self.csv_path = Path(run_dir) / "metrics.csv"
        self.columns: list[str] | None = None
        if self.csv_path.is_file() and self.csv_path.stat().st_size > 0:
            with self.csv_path.open() as f:
                self.columns = next(csv.reader(f))

    def write(self, row: dict[str, float]) -> None:
        """Append `row`; NaN (a figure not measured this iteration) is written as JSON null / an empty cell."""
        row = {key: None if isinstance(value, float) and math.isnan(value) else value for key, value in row.items()}
        with self.jsonl_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        new_file = self.columns is None
        if new_file:
            self.columns = list(row)
        with self.csv_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
            if new_file:
                writer.writeheader()
            writer.writerow(row)


def read_metrics(jsonl_path: Path) -> list[dict]:
    """The rows of a metrics.jsonl file."""
    return [json.loads(line) for line in Path(jsonl_path).read_text().splitlines() if line.strip()]


def plot_learning_curve(rows: list[dict], png_path: Path, title: str) -> None:
    """Success rate and episodic return against env steps (training episodes; evaluations as markers)."""
    fig, (ax_success, ax_return) = plt.subplots(1, 2, figsize=(11, 4))
    steps = [r["global_step"] for r in rows]

    def series(key):
        points = [(s, r[key]) for s, r in zip(steps, rows) if r.get(key) is not None]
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
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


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
