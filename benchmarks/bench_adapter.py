"""Per-frame cost of the diffusion adapter: latent, partial denoise (the miner's probe) and, as the
baseline in the same process, full sampling from noise (what the policy does at inference).

    python benchmarks/bench_adapter.py [--down_dims 64,128,256] [--batch 256] [--scheduler DDIM]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--down_dims", default="64,128,256")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--scheduler", default="DDIM", choices=["DDIM", "DDPM"])
    p.add_argument("--inference_steps", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)

    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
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
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times) / b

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
