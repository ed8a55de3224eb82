"""Per-frame cost of the policy adapters: latent, partial denoise (the miner's probe) and, as the
baseline in the same process, full sampling from noise (what the policy does at inference).

    python benchmarks/bench_adapter.py [--down_dims 64,128,256] [--batch 256] [--scheduler DDIM]
    python benchmarks/bench_adapter.py --policy pi0 [--batch 64]      # also pi05, smolvla, vla (all three)

The VLAs are the tiny offline test configs of ``tests/vla_helpers.py`` (random weights, 32 px camera, chunk
8, 10 Euler steps): the numbers are the adapter's overhead structure (what share of full sampling the
probe costs, and the latent against both), not the cost of a 3B-parameter pi0. They need the ``[vla]``
extra (LeRobot's pi/smolvla extras).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch


def _best(fn, repeats: int, frames: int) -> float:
    """Best-of-``repeats`` wall time of ``fn()``, per frame."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times) / frames


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--policy", default="diffusion", choices=["diffusion", "pi0", "pi05", "smolvla", "vla"])
    p.add_argument("--down_dims", default="64,128,256")
    p.add_argument("--batch", type=int, default=None, help="frames per call (diffusion 256, VLAs 64)")
    p.add_argument("--scheduler", default="DDIM", choices=["DDIM", "DDPM"])
    p.add_argument("--inference_steps", type=int, default=10)
    p.add_argument("--level", type=float, default=0.2)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)

    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    if args.policy == "diffusion":
        bench_diffusion(args)
    else:
        for policy_type in ("pi0", "pi05", "smolvla") if args.policy == "vla" else (args.policy,):
            bench_vla(args, policy_type)


def bench_vla(args, policy_type: str) -> None:
    """Tiny VLA from the test helpers on a generated 2-task camera dataset; batches are real frames."""
    import vla_helpers as H

    from lerobot_anchors.adapters import make_adapter

    tmp = Path(tempfile.mkdtemp())
    root = tmp / f"ds_{policy_type}"
    H.write_camera_dataset(root, f"local/bench_{policy_type}", episodes_per_task=1, length=16)
    ds, policy, pre = H.load(root, f"local/bench_{policy_type}", policy_type, tmp / "assets")
    policy.config.num_inference_steps = policy.config.num_steps = args.inference_steps
    frames = H.preprocess(ds, pre, range(len(ds)))
    b = args.batch or 64
    rows = torch.arange(b) % len(ds)
    batch = {k: v[rows] for k, v in frames.items() if isinstance(v, torch.Tensor)}
    adapter = make_adapter(policy)
    gen = torch.Generator().manual_seed(0)
    n_params = sum(p.numel() for p in policy.parameters())
    t_enc = _best(lambda: adapter.encode(batch), args.repeats, b)
    t_dis = _best(lambda: adapter.action_disagreement(batch, args.level, generator=gen), args.repeats, b)
    t_both = _best(lambda: adapter.encode_and_disagreement(batch, args.level, generator=gen), args.repeats, b)
    t_full = _best(lambda: policy.predict_action_chunk(batch), args.repeats, b)
    t_ours_full = _best(lambda: adapter.denoise_from(batch, 1.0, generator=gen), args.repeats, b)
    print(
        f"policy {policy_type} params={n_params:,} latent_dim={adapter.latent_dim} batch={b} "
        f"Euler steps at level {args.level}: {adapter.euler_steps(args.level)} of {adapter.euler_steps(1.0)}"
    )
    print(f"encode                          {t_enc * 1e3:9.3f} ms/frame")
    print(f"action_disagreement ({args.level})       {t_dis * 1e3:9.3f} ms/frame")
    print(f"encode_and_disagreement         {t_both * 1e3:9.3f} ms/frame")
    print(f"denoise_from(1.0)               {t_ours_full * 1e3:9.3f} ms/frame")
    print(f"policy.predict_action_chunk     {t_full * 1e3:9.3f} ms/frame (baseline)")
    print(
        f"ratios vs predict_action_chunk: encode {t_enc / t_full:.2f}, disagreement {t_dis / t_full:.2f}, "
        f"encode+disagreement {t_both / t_full:.2f}, denoise_from(1.0) {t_ours_full / t_full:.2f}"
    )


def bench_diffusion(args) -> None:
    from conftest import make_lowdim_dataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies import make_policy
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_anchors.adapters import make_adapter

    root = Path(tempfile.mkdtemp()) / "ds"
    meta = make_lowdim_dataset(root, episodes_per_task=1, length=20).meta
    cfg = DiffusionConfig(
        n_obs_steps=2,
        horizon=16,
        n_action_steps=8,
        device="cpu",
        push_to_hub=False,
        down_dims=tuple(int(x) for x in args.down_dims.split(",")),
        noise_scheduler_type=args.scheduler,
        num_inference_steps=args.inference_steps if args.scheduler == "DDIM" else None,
    )
    args.batch = args.batch or 256
    assert resolve_delta_timestamps(cfg, meta)
    policy = make_policy(cfg, ds_meta=meta)
    adapter = make_adapter(policy)
    b = args.batch
    batch = {
        "observation.state": torch.randn(b, 2, 4),
        "observation.environment_state": torch.randn(b, 2, 6),
        "action": torch.randn(b, 16, 2).clamp(-1, 1),
        "action_is_pad": torch.zeros(b, 16, dtype=torch.bool),
    }
    gen = torch.Generator().manual_seed(0)

    def best(fn) -> float:
        return _best(fn, args.repeats, b)

    n_params = sum(p.numel() for p in policy.parameters())
    t_enc = best(lambda: adapter.encode(batch))
    t_dis = best(lambda: adapter.action_disagreement(batch, 0.2, generator=gen))
    t_full = best(lambda: adapter.denoise_from(batch, 1.0, generator=gen))
    print(
        f"policy down_dims={args.down_dims} params={n_params:,} scheduler={args.scheduler} "
        f"steps at level 0.2: {len(adapter.denoise_timesteps(0.2))} of {len(adapter.denoise_timesteps(1.0))}"
    )
    print(f"encode                     {t_enc * 1e6:9.1f} us/frame")
    print(f"action_disagreement (0.2)  {t_dis * 1e3:9.3f} ms/frame")
    print(f"full sampling (baseline)   {t_full * 1e3:9.3f} ms/frame")
    print(f"ratio disagreement / full sampling: {t_dis / t_full:.2f}")


if __name__ == "__main__":
    main()
