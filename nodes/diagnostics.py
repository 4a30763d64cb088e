"""A node's health figures (counters and latency samples), exported where people and tests can read them:
published as TrainingMetrics on /precontrol/metrics and written as JSON to
$PRECONTROL_RUN_DIR/metrics/diagnostics/<node>.json (when the run directory is set).

    diagnostics = Diagnostics(node, source="actor0")
    diagnostics.count("stale_frames")
    diagnostics.sample("step_latency_s", 0.004)
    diagnostics.publish(step=..., version=...)    # from a timer or at chunk boundaries
"""
import json
import os
from collections import Counter, deque
from pathlib import Path

import numpy as np

from msgs_py.metrics import metrics_msg
from nodes.graph import METRICS, METRICS_QOS
from precontrol_interfaces.msg import TrainingMetrics

LATENCY_WINDOW = 2000
"""Latency samples kept per name: percentiles describe the recent past, and memory stays bounded."""


def percentiles(samples) -> dict[str, float]:
    """p50 / p99 / max / mean of a sample window; empty windows give no figures."""
    if not samples:
        return {}
    values = np.asarray(samples, dtype=np.float64)
    return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99)),
            "max": float(values.max()), "mean": float(values.mean())}


class Diagnostics:
    def __init__(self, node, source: str):
        self.node, self.source = node, source
        self.counters: Counter[str] = Counter()
        self.gauges: dict[str, float] = {}
        self.samples: dict[str, deque] = {}
        self.publisher = node.create_publisher(TrainingMetrics, METRICS, METRICS_QOS)
        run_dir = os.environ.get("PRECONTROL_RUN_DIR")
        self.path = (Path(run_dir) / "metrics" / "diagnostics" / f"{source}.json") if run_dir else None

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def set(self, name: str, value: float) -> None:
        self.gauges[name] = float(value)

    def sample(self, name: str, value: float) -> None:
        self.samples.setdefault(name, deque(maxlen=LATENCY_WINDOW)).append(float(value))

    def figures(self) -> dict[str, float]:
        """Flat name -> value: counters, gauges, and <sample name>/p50 ... for each sample window."""
        figures = {f"counters/{k}": float(v) for k, v in self.counters.items()}
        figures.update({f"gauges/{k}": v for k, v in self.gauges.items()})
        # The node toolkit counts malformed messages per topic; they belong with the node's other counters.
        for topic, n in getattr(self.node, "malformed_messages", {}).items():
            figures[f"malformed/{topic}"] = float(n)
        for name, window in self.samples.items():
            figures.update({f"{name}/{stat}": v for stat, v in percentiles(window).items()})
        return figures

    def publish(self, step: int = 0, version: int = 0) -> dict[str, float]:
        """Publish the figures and write the file."""
        figures = self.figures()
        self.publisher.publish(metrics_msg(self.source, max(step, 0), max(version, 0), figures))
        self.write(step, version, figures)
        return figures

    def write(self, step: int = 0, version: int = 0, figures: dict[str, float] | None = None) -> None:
        """Write the file only (at shutdown, when the context may be gone and nothing can be published)."""
        figures = self.figures() if figures is None else figures
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps({"source": self.source, "step": step, "version": version, **figures},
                                      indent=1) + "\n")
            tmp.replace(self.path)  # readers never see a half-written file
