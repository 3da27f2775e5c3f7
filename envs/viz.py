"""Pictures of the driving stand-ins: a top-down track plot and episode GIFs.

    python -m envs.viz plot lanekeeping-relative --out track.png      # trajectory coloured by speed
    python -m envs.viz gif combined --out episode.gif --steps 300      # rgb_array frames -> GIF

From Python: `plot_track(env, rollout)`, `record_frames(env, policy)`, `save_gif(frames, path)`.
Only matplotlib (and Pillow, which matplotlib depends on) are needed; ``.mp4`` output uses imageio
when it is installed.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Sequence

import numpy as np


def _base(env):
    return getattr(env, "unwrapped", env)


def plot_track(env, rollout: dict | None = None, ax=None, path: str | None = None, title: str | None = None):
    """Draw the env's road from above and, optionally, a driven trajectory coloured by speed.

    `rollout` is a dict with arrays ``x``, ``y``, ``speed`` (as `envs.controllers.run_episode(...,
    record=True)` returns). The y axis points down, as in the rendering (positive steer turns right).
    Returns the matplotlib Axes; saves a PNG when `path` is given.
    """
    import matplotlib

    if path is not None and ax is None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    base = _base(env)
    track = base._track
    hw = 0.5 * track.width
    if ax is None:
        _, ax = plt.subplots(figsize=(7, 7) if track.closed else (10, 2.5))
    for lat, style in ((-hw, "-"), (hw, "-")):
        xs, ys = track.polyline(lat)
        ax.plot(xs, ys, style, color="0.35", lw=0.8)
    xs, ys = track.polyline(0.0)
    ax.plot(xs, ys, "--", color="0.7", lw=0.6)
    x0, y0, h0 = track.start
    ax.annotate(
        "start",
        (x0, y0),
        xytext=(x0 + 40 * np.cos(h0) - 20, y0 + 40 * np.sin(h0) - 25),
        arrowprops={"arrowstyle": "->", "color": "0.3"},
        fontsize=8,
    )
    if rollout is not None and len(rollout["x"]) > 1:
        pts = np.column_stack([rollout["x"], rollout["y"]]).reshape(-1, 1, 2)
        segs = np.concatenate([pts[:-1], pts[1:]], axis=1)
        speed = np.asarray(rollout["speed"], dtype=float)
        lc = LineCollection(segs, cmap="viridis", linewidths=2.0)
        lc.set_array(0.5 * (speed[:-1] + speed[1:]))
        ax.add_collection(lc)
        cb = ax.figure.colorbar(lc, ax=ax, fraction=0.04, pad=0.02)
        cb.set_label("speed [m/s]")
        ax.plot(rollout["x"][-1], rollout["y"][-1], "o", color="crimson", ms=4)
    ax.set_aspect("equal" if track.closed else "auto")
    ax.invert_yaxis()  # highway-env's y axis points down
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title)
    if path is not None:
        ax.figure.tight_layout()
        ax.figure.savefig(path, dpi=120)
    return ax


def record_frames(
    env, policy: Callable | None = None, seed: int | None = 0, max_steps: int = 300, every: int = 1
) -> list[np.ndarray]:
    """Run one episode (env made with ``render_mode="rgb_array"``) and return every `every`-th frame."""
    if _base(env).render_mode != "rgb_array":
        raise ValueError("record_frames needs an env made with render_mode='rgb_array'")
    if policy is None:
        policy = lambda obs: env.action_space.sample()  # noqa: E731
    obs, _ = env.reset(seed=seed)
    frames = [env.render()]
    for t in range(1, max_steps + 1):
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        if t % every == 0 or terminated or truncated:
            frames.append(env.render())
        if terminated or truncated:
            break
    return frames


def save_gif(frames: Sequence[np.ndarray], path: str, fps: float = 10.0) -> str:
    """Write HxWx3 uint8 frames as an animated GIF (Pillow) or, for ``.mp4``, with imageio."""
    if not frames:
        raise ValueError("no frames to save")
    if path.lower().endswith(".mp4"):
        try:
            import imageio.v2 as imageio
        except ImportError as e:  # pragma: no cover - optional
            raise ImportError("saving .mp4 needs imageio (and imageio-ffmpeg); use .gif instead") from e
        imageio.mimsave(path, [np.asarray(f) for f in frames], fps=fps)
        return path
    from PIL import Image

    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    images[0].save(
        path,
        save_all=True,
        append_images=images[1:],
        duration=max(1, int(round(1000.0 / fps))),
        loop=0,
        optimize=False,
    )
    return path


def main(argv: list[str] | None = None) -> int:
    import envs
    from envs.controllers import make_controller, run_episode

    p = argparse.ArgumentParser(prog="python -m envs.viz", description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["plot", "gif"])
    p.add_argument("env", help="driving alias, e.g. lanekeeping-relative")
    p.add_argument("--out", required=True, help="output .png (plot) or .gif/.mp4 (gif)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=1000, help="max steps")
    p.add_argument("--every", type=int, default=1, help="gif: keep every n-th frame")
    p.add_argument("--random", action="store_true", help="random actions instead of the controller")
    args = p.parse_args(argv)

    if args.what == "plot":
        env = envs.make(args.env)
        policy = (lambda obs: env.action_space.sample()) if args.random else make_controller(args.env)
        out = run_episode(env, policy, seed=args.seed, max_steps=args.steps, record=True)
        who = "random actions" if args.random else "reference controller"
        title = f"{args.env}: {who}, return {out['return']:.0f} in {out['length']} steps"
        plot_track(env, out, path=args.out, title=title)
    else:
        env = envs.make(args.env, render_mode="rgb_array")
        policy = (lambda obs: env.action_space.sample()) if args.random else make_controller(args.env)
        frames = record_frames(env, policy, seed=args.seed, max_steps=args.steps, every=args.every)
        save_gif(frames, args.out, fps=10.0 / args.every)
    env.close()
    print(f"wrote {os.path.abspath(args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
