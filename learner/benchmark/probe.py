"""Linear probe: is the frozen embedding a real representation of the scene?

FrankaReach wrist frames are embedded by each encoder; a ridge regressor (and a small MLP) maps embedding -> goal
position (world frame), goal - hand (what the camera sees) and hand position (the camera's own pose, seen as the
table's), fitted on a train split of episodes and scored on held-out episodes (each reset draws a new goal, so no
goal appears in both splits). Raw pixels give a reference.

    python -m learner.benchmark.probe [--encoders default,random] [--episodes 800] [--out runs/probe] [--frames F.npz]
Prints a table and one JSON line; writes probe.json and probe.png (predicted vs true, test split) to --out.
"""

import argparse
import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import sim as sim_package  # noqa: E402
from learner.benchmark.features import encoder_name  # noqa: E402
from learner.config_cli import add_config_arguments  # noqa: E402
from learner.metrics import save_figure  # noqa: E402
from learner.vision.encoder import load_encoder  # noqa: E402

# FrankaReach's oracle state: proprio (18), then hand (3), goal (3), goal - hand (3) (sim/tasks.py).
PROPRIO_DIM = 18
TARGETS = {
    "goal": slice(PROPRIO_DIM + 3, PROPRIO_DIM + 6),
    "goal_minus_hand": slice(PROPRIO_DIM + 6, PROPRIO_DIM + 9),
    "hand": slice(PROPRIO_DIM, PROPRIO_DIM + 3),
}


@dataclass(frozen=True)
class ProbeConfig:
    episodes: int = 800
    """Goals drawn (one per env reset); frames of one episode stay in one split."""
    frames_per_episode: int = 3
    """Frames taken along each episode's random motion, every `frame_every` steps from the reset."""
    frame_every: int = 4
    """Control steps between the frames of an episode."""
    num_envs: int = 8
    """Envs stepped together."""
    test_fraction: float = 0.25
    """Fraction of episodes held out for scoring."""
    seed: int = 0
    """Seeds the envs, the motions and the split."""


def collect_frames(cfg: ProbeConfig, image_size: int) -> dict[str, np.ndarray]:
    """-> images (M, S, S, 3) uint8, episode (M,), and each TARGETS entry (M, 3), M = episodes x frames."""
    from sim import EnvConfig, make_vec_env

    env = make_vec_env(EnvConfig(task="FrankaReach", num_envs=cfg.num_envs, image_size=image_size, seed=cfg.seed))
    rng = np.random.default_rng(cfg.seed)
    images, states, episodes = [], [], []
    try:
        for round_ in range(-(-cfg.episodes // cfg.num_envs)):
            obs = env.reset()
            action = np.zeros((cfg.num_envs, env.action_dim), np.float32)
            for step in range(cfg.frames_per_episode * cfg.frame_every):
                if step % cfg.frame_every == 0:
                    images.append(obs.image)
                    states.append(obs.state)
                    episodes.append(round_ * cfg.num_envs + np.arange(cfg.num_envs))
                # Smooth random motion, so that the hand (and the view) moves about the home pose.
                action = np.clip(0.9 * action + 0.15 * rng.standard_normal(action.shape), -1, 1).astype(np.float32)
                obs, _, _, _ = env.step(action)
    finally:
        env.close()
    state = np.concatenate(states)
    out = {"images": np.concatenate(images), "episode": np.concatenate(episodes)}
    out.update({name: state[:, s].astype(np.float64) for name, s in TARGETS.items()})
    return out


def sim_fingerprint() -> str:
    """A digest of the simulator's sources and assets: frames cached from another scene or camera are stale."""
    root = Path(sim_package.__file__).parent
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


def load_or_collect(cfg: ProbeConfig, image_size: int, cache: Path | None) -> dict[str, np.ndarray]:
    """collect_frames, or its earlier result from cache (an .npz written by a run with the same configuration and
    the same simulator); a cache of anything else is collected afresh and overwritten."""
    stamp = json.dumps(dict(asdict(cfg), image_size=image_size, sim=sim_fingerprint()), sort_keys=True)
    if cache is not None and cache.is_file():
        with np.load(cache, allow_pickle=False) as f:
            if str(f["config"]) == stamp:
                return {k: f[k] for k in f.files if k != "config"}
            print(
                f"[probe] {cache} holds frames of another configuration or simulator ({f['config']}): "
                "collecting afresh",
                flush=True,
            )
    start = time.perf_counter()
    data = collect_frames(cfg, image_size)
    print(
        f"[probe] {len(data['images'])} frames of {cfg.episodes} episodes in {time.perf_counter() - start:.0f} s",
        flush=True,
    )
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, config=np.array(stamp), **cast(dict[str, Any], data))  # numpy's stub reads keys as options
    return data


def ridge_path(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, lams) -> np.ndarray:
    """Ridge regression on standardised features for several strengths at the cost of one: the n x n Gram matrix
    is decomposed once (dual form, so 12288-d pixel features stay cheap).

    x: (n, d), y: (n, k), lams: (L,) -> predictions (L, m, k); the penalty is lam x d."""
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    a, b = (x_train - mean) / std, (x_test - mean) / std
    y_mean = y_train.mean(0)
    s, u = np.linalg.eigh(a @ a.T)
    cross = (b @ a.T) @ u  # (m, n)
    proj = u.T @ (y_train - y_mean)  # (n, k)
    return np.stack([cross @ (proj / (s + lam * a.shape[1])[:, None]) + y_mean for lam in lams])


def ridge_fit_predict(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, lam: float) -> np.ndarray:
    """x: (n, d), y: (n, k) -> ridge predictions (m, k) for one strength."""
    return ridge_path(x_train, y_train, x_test, [lam])[0]


def mlp_fit_predict(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_val: np.ndarray,
    y_val: np.ndarray,
    x_test: np.ndarray,
    seed: int,
    hidden: int = 256,
    steps: int = 1000,
) -> np.ndarray:
    """A 2-hidden-layer MLP (standardised inputs and targets, Adam, weight decay), stopped at its best validation
    loss. x: (n, d), y: (n, k) -> predictions for x_test (m, k)."""
    import torch

    torch.manual_seed(seed)
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    y_mean, y_std = y_train.mean(0), y_train.std(0) + 1e-9

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=torch.float32)

    xt, yt, xv, yv = (
        t((x_train - mean) / std),
        t((y_train - y_mean) / y_std),
        t((x_val - mean) / std),
        t((y_val - y_mean) / y_std),
    )
    net = torch.nn.Sequential(
        torch.nn.Linear(x_train.shape[1], hidden),
        torch.nn.GELU(),
        torch.nn.Linear(hidden, hidden),
        torch.nn.GELU(),
        torch.nn.Linear(hidden, y_train.shape[1]),
    )
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-2)
    best = float("inf")
    best_state: dict[str, torch.Tensor] | None = None  # None until the first validation
    for step in range(steps):
        idx = torch.randint(0, len(xt), (128,))
        loss = ((net(xt[idx]) - yt[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 49:
            with torch.no_grad():
                val = float(((net(xv) - yv) ** 2).mean())
            if val < best:
                best, best_state = val, {k: v.clone() for k, v in net.state_dict().items()}
    if best_state is not None:  # with fewer than 50 steps the last weights are all there is
        net.load_state_dict(best_state)
    with torch.no_grad():
        return net(t((x_test - mean) / std)).numpy() * y_std + y_mean


def r2(y: np.ndarray, pred: np.ndarray) -> float:
    """Coefficient of determination, averaged over the output coordinates."""
    return float(np.mean(1 - ((y - pred) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)))


def probe_features(
    features: np.ndarray, data: dict, train: np.ndarray, test: np.ndarray, seed: int, with_mlp: bool = True
) -> dict:
    """Ridge with its strength chosen on a validation split of train episodes, and a small MLP stopped early on the
    same split; -> test R^2 and RMSE per target, for both."""
    rng = np.random.default_rng(seed)
    train_episodes = np.unique(data["episode"][train])
    val_episodes = rng.choice(train_episodes, len(train_episodes) // 5, replace=False)
    val = train & np.isin(data["episode"], val_episodes)
    fit = train & ~val
    x = features.astype(np.float64)
    lams = 10.0 ** np.arange(-4, 3)
    y_all = np.concatenate([data[name] for name in TARGETS], axis=1)
    val_preds = ridge_path(x[fit], y_all[fit], x[val], lams)
    test_preds = ridge_path(x[train], y_all[train], x[test], lams)
    result = {}
    for i, name in enumerate(TARGETS):
        y, cols = data[name], slice(3 * i, 3 * i + 3)
        best = int(np.argmax([r2(y[val], p[:, cols]) for p in val_preds]))
        lam, pred = lams[best], test_preds[best][:, cols]
        result[name] = {
            "r2": round(r2(y[test], pred), 4),
            "rmse_cm": rmse_cm(y[test], pred),
            "ridge_lambda": float(lam),
            "pred": pred,
        }
        if with_mlp:
            mlp = mlp_fit_predict(x[fit], y[fit], x[val], y[val], x[test], seed)
            result[name].update(mlp_r2=round(r2(y[test], mlp), 4), mlp_rmse_cm=rmse_cm(y[test], mlp))
    return result


def rmse_cm(y: np.ndarray, pred: np.ndarray) -> float:
    """Root mean squared 3-D error in centimetres."""
    return round(100 * float(np.sqrt(((y - pred) ** 2).sum(1).mean())), 2)


def plot_predictions(path: Path, results: dict, data: dict, test: np.ndarray) -> None:
    names = list(results)
    fig, axes = plt.subplots(len(TARGETS), len(names), figsize=(3.2 * len(names), 3.2 * len(TARGETS)), squeeze=False)
    for j, name in enumerate(names):
        for i, target in enumerate(TARGETS):
            ax = axes[i, j]
            y, pred = data[target][test], results[name][target]["pred"]
            for k, axis in enumerate("xyz"):
                ax.scatter(y[:, k], pred[:, k], s=3, alpha=0.4, label=axis)
            lo, hi = y.min(), y.max()
            ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
            ax.set_title(f"{encoder_name(name)}: {target}\nR2 {results[name][target]['r2']:.3f}", fontsize=9)
            ax.set_xlabel("true (m)", fontsize=8)
            ax.set_ylabel("predicted (m)", fontsize=8)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description="linear probe of frozen encoders on FrankaReach goal positions",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--encoders", default="default,random", help="load_encoder sources, comma-separated")
    parser.add_argument("--precision", default="auto")
    parser.add_argument("--out", default="runs/probe")
    parser.add_argument("--frames", default="", help="an .npz cache of the collected frames (read if present)")
    parser.add_argument("--collect-only", action="store_true", help="collect (and cache) the frames, then stop")
    add_config_arguments(parser, ProbeConfig)
    args = parser.parse_args(argv)
    cfg = ProbeConfig(**{k: getattr(args, k) for k in ProbeConfig.__dataclass_fields__})
    encoders = {source: load_encoder(source, precision=args.precision) for source in args.encoders.split(",")}
    sizes = {e.image_size for e in encoders.values()}
    if len(sizes) != 1:
        raise ValueError(f"the encoders take different image sizes {sorted(sizes)}; probe them separately")
    if args.collect_only:
        load_or_collect(cfg, sizes.pop(), Path(args.frames) if args.frames else None)
        return
    data = load_or_collect(cfg, sizes.pop(), Path(args.frames) if args.frames else None)
    rng = np.random.default_rng(cfg.seed)
    episodes = np.unique(data["episode"])
    test = np.isin(data["episode"], rng.choice(episodes, int(len(episodes) * cfg.test_fraction), replace=False))
    train = ~test

    features = {}
    for name, enc in encoders.items():
        start = time.perf_counter()
        features[name] = enc.encode(data["images"])
        print(
            f"[probe] {name}: {len(data['images'])} frames encoded in {time.perf_counter() - start:.0f} s", flush=True
        )
    features["pixels"] = data["images"].reshape(len(data["images"]), -1).astype(np.float32) / 255.0
    results = {}
    for name, f in features.items():
        start = time.perf_counter()
        # Raw pixels (12288-d) get the ridge only: an MLP on them costs minutes on a CPU and is only a reference.
        results[name] = probe_features(f, data, train, test, cfg.seed, with_mlp=name != "pixels")
        print(f"[probe] {name}: regressions fitted in {time.perf_counter() - start:.0f} s", flush=True)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plot_predictions(out / "probe.png", results, data, test)
    summary: dict[str, Any] = {
        "probe": "FrankaReach goal position, ridge on frozen embeddings",
        "config": asdict(cfg),
        "frames": {"train": int(train.sum()), "test": int(test.sum())},
        "results": {
            name: {t: {k: v for k, v in r.items() if k != "pred"} for t, r in res.items()}
            for name, res in results.items()
        },
    }
    (out / "probe.json").write_text(json.dumps(summary, indent=1))
    print(f"{'features':>40} | " + " | ".join(f"{t:>15} R2 ridge/mlp, rmse cm" for t in TARGETS))
    for name, res in summary["results"].items():
        print(
            f"{name:>40} | "
            + " | ".join(
                f"{res[t]['r2']:7.3f} {res[t].get('mlp_r2', float('nan')):7.3f}  "
                f"{res[t]['rmse_cm']:6.2f} {res[t].get('mlp_rmse_cm', float('nan')):6.2f}"
                for t in TARGETS
            )
        )
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
