"""Policy adapters from other packages: the ``lerobot_anchors.adapters`` entry-point group and the spec registry.

The fixture package ``tests/fixtures/toy_adapter`` (outside ``src/``) declares an adapter for LeRobot's ACT
policy, which has no built-in adapter; made visible in this interpreter (``fixtures.visible``), it is picked
up by validation, ``make_adapter`` and a real continual run that mines anchors with it, with no edit to the
plugin. Without it, ACT is refused for the mining samplers as before.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from fixtures.visible import visible_package, write_dist, write_dist_info
from support import TINY_ACT

from lerobot_anchors import adapters as A
from lerobot_anchors.adapters.registry import AdapterSpec


@pytest.fixture
def toy_adapter(tmp_path):
    """The toy adapter package, visible (entry point + import) for the duration of one test."""
    A.reload_adapters()
    with visible_package("toy_adapter", tmp_path):
        A.reload_adapters()
        yield
    A.reload_adapters()


def _tiny_act_policy(dataset):
    """A tiny ACT policy and its preprocessor for ``dataset`` (a LeRobotDataset's metadata drives both)."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    repo_id, root = dataset
    meta = LeRobotDataset(repo_id, root=root, video_backend="pyav").meta
    cfg = ACTConfig(
        chunk_size=4, n_action_steps=4, dim_model=16, n_heads=2, dim_feedforward=32,
        n_encoder_layers=1, n_decoder_layers=1, use_vae=False, device="cpu",
    )
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return cfg, meta, policy, pre


# ----------------------------------------------------------------------------------------------------------
# The registry (unit)
# ----------------------------------------------------------------------------------------------------------
def test_builtin_specs_replace_the_parallel_tables():
    assert A.adapter_types()[:4] == ("diffusion", "pi0", "pi05", "smolvla")
    for name in ("diffusion", "pi0", "pi05", "smolvla"):
        spec = A.adapter_spec(name)
        assert spec.policy_type == name and A.ADAPTERS[name] == spec.target
        assert A.DEFAULT_DISAGREEMENT_THRESHOLD[name] == spec.disagreement_threshold
        assert A.ADAPTER_REQUIREMENTS[name] == (spec.requires, spec.extra)
    assert A.adapter_spec("diffusion").install_command() == "pip install 'lerobot_policy_anchors[diffusion]'"
    assert A.adapter_spec("act") is None and "act" not in A.ADAPTERS
    assert A.DEFAULT_DISAGREEMENT_THRESHOLD.get("act", "heldout") == "heldout"
    with pytest.raises(ValueError, match="disagreement_threshold='median'"):
        AdapterSpec("x", "m:C", "median")
    with pytest.raises(ValueError, match="'module:Class'"):
        AdapterSpec("x", "no_colon")


def test_missing_requirements_name_the_install_command(monkeypatch):
    spec = AdapterSpec("diffusion", "m:C", requires=("diffusers", "surely_not_installed_mod"), extra="diffusion")
    monkeypatch.setitem(A.registry.BUILTIN, "diffusion", spec)
    message = A.adapter_dependency_error("diffusion")
    assert "surely_not_installed_mod" in message and "diffusers" not in message.split("needs")[1].split("(")[0]
    assert message.endswith("pip install 'lerobot_policy_anchors[diffusion]'")


def test_a_third_party_adapter_is_registered_by_its_entry_point(toy_adapter, tiny_dataset):
    assert "act" in A.adapter_types() and "act" in A.ADAPTERS
    spec = A.adapter_spec("act")
    assert spec.origin == "entry point toy_adapter:ADAPTER" and A.ADAPTERS["act"] == "toy_adapter.act:ACTAdapter"
    assert A.DEFAULT_DISAGREEMENT_THRESHOLD["act"] == "top_share"  # the spec's rule, not the default
    assert A.adapter_dependency_error("act") is None
    _, _, policy, _ = _tiny_act_policy(tiny_dataset)
    adapter = A.make_adapter(policy)
    assert type(adapter).__name__ == "ACTAdapter" and isinstance(adapter, A.PolicyAdapter)
    assert (adapter.horizon, adapter.action_dim, adapter.latent_dim) == (4, 2, 4 + 6)


def test_without_the_package_act_has_no_adapter_again(tiny_dataset, tmp_path):
    with visible_package("toy_adapter", tmp_path):
        A.reload_adapters()
        assert "act" in A.ADAPTERS
    A.reload_adapters()
    assert "act" not in A.ADAPTERS
    assert "supported policy types: diffusion, pi0, pi05, smolvla" in A.adapter_dependency_error("act")
    _, _, policy, _ = _tiny_act_policy(tiny_dataset)
    with pytest.raises(TypeError, match="entry-point group 'lerobot_anchors.adapters'"):
        A.make_adapter(policy)


def test_broken_or_shadowing_entry_points_are_reported_not_fatal(tmp_path, monkeypatch, caplog):
    """A broken third-party adapter names itself when its type is used; one that claims a built-in type is
    ignored with a warning; the built-ins keep working."""
    import sys

    site = tmp_path / "site"
    write_dist(
        site,
        "bad-adapters",
        "0.0.1",
        {
            "lerobot_anchors.adapters": {
                "broken": "no_such_module_xyz:SPEC",
                "diffusion": "no_such_module_xyz:OTHER",
                "wrongname": "lerobot_anchors.adapters.registry:BUILTIN",
            }
        },
    )
    monkeypatch.syspath_prepend(str(site))
    A.reload_adapters()
    try:
        with caplog.at_level("WARNING"):
            types = A.adapter_types()
        assert "broken" in types and types.count("diffusion") == 1
        assert "shadows a built-in" in caplog.text
        assert A.ADAPTERS["diffusion"] == "lerobot_anchors.adapters.diffusion:DiffusionAdapter"
        message = A.adapter_dependency_error("broken")
        assert "entry point no_such_module_xyz:SPEC" in message and "could not be loaded" in message
        assert "neither an AdapterSpec nor an adapter class" in A.adapter_dependency_error("wrongname")
        assert A.DEFAULT_DISAGREEMENT_THRESHOLD.get("broken", "heldout") == "heldout"
    finally:
        sys.path.remove(str(site))
        A.reload_adapters()


def test_dist_info_writer_mirrors_the_fixture_pyproject(tmp_path):
    from importlib.metadata import PathDistribution

    dist = PathDistribution(write_dist_info(Path(__file__).parent / "fixtures" / "toy_adapter", tmp_path))
    assert dist.metadata["Name"] == "toy-adapter"
    (ep,) = [e for e in dist.entry_points if e.group == "lerobot_anchors.adapters"]
    assert (ep.name, ep.value) == ("act", "toy_adapter:ADAPTER")


# ----------------------------------------------------------------------------------------------------------
# Mining with it (integration)
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.integration
def test_the_third_party_adapter_mines_anchors_directly(toy_adapter, tiny_dataset):
    """encode_frames + mine_anchors over a tiny ACT policy: the miner's own inputs, through the adapter."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_anchors.adapters.encode import encode_frames
    from lerobot_anchors.anchors.miner import mine_anchors

    cfg, meta, policy, pre = _tiny_act_policy(tiny_dataset)
    repo_id, root = tiny_dataset
    ds = LeRobotDataset(repo_id, root=root, video_backend="pyav", delta_timestamps=resolve_delta_timestamps(cfg, meta))
    adapter = A.make_adapter(policy)
    task = np.asarray([ds.hf_dataset[i]["task_index"].item() for i in range(len(ds))])
    old, new = np.flatnonzero(task == 0), np.flatnonzero(task == 1)
    enc_old = encode_frames(adapter, ds, old, preprocessor=pre, batch_size=32)
    enc_new = encode_frames(adapter, ds, new, preprocessor=pre, batch_size=32, level=0.2, generator_seed=1)
    assert enc_old["latents"].shape == (len(old), 10) and enc_new["disagreement"].shape == (len(new),)
    assert np.isfinite(enc_new["disagreement"]).all() and enc_new["disagreement"].std() > 0
    result = mine_anchors(enc_old["latents"], enc_new["latents"], enc_new["disagreement"], anchor_share=0.2)
    assert result.disagreement_rule == "top_share"  # no held-out disagreement given
    assert len(result.anchor_indices) == int(np.ceil(0.2 * len(old))) and len(result.scores) == len(old)


@pytest.mark.integration
def test_a_continual_run_mines_with_the_third_party_adapter(toy_adapter, tiny_dataset, tmp_path):
    """``--policy.type=act --continual.sampler=anchor`` runs end to end in-process: validation accepts ACT,
    the step-2 rule comes from the spec, task 1's buffer holds mined anchors."""
    from support import TINY_TASKS, run_main

    repo_id, root = tiny_dataset
    out = tmp_path / "run"
    res = run_main(
        "lerobot-continual-train",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_ACT,
        f"--continual.tasks=[{TINY_TASKS[0]},{TINY_TASKS[1]}]",
        "--continual.eval.enable=false",
        "--continual.sampler=anchor",
        "--continual.steps_per_task=2",
        "--continual.buffer.budget=0.2",
        "--batch_size=4",
        "--log_freq=0",
        f"--output_dir={out}",
    )
    assert res.returncode == 0, res.stderr[-4000:]
    tasks = sorted((out / "continual" / "tasks").iterdir())
    report = json.loads((tasks[1] / "mining_report.json").read_text())
    assert report["step2"]["rule"] == "top_share"  # the toy spec's default, not diffusion's "heldout"
    assert report["n_old"] > 0 and report["summary"]["n_anchors"] > 0
    manifest = json.loads((tasks[1] / "buffer_manifest.json").read_text())
    assert manifest["sampler"] == "anchor" and len(manifest["indices"]) > 0
    assert "anchor" in set(manifest.get("reasons", []))


def test_mining_a_diffusion_policy_without_diffusers_names_the_extra_before_any_work(tiny_dataset, tmp_path, monkeypatch):
    """diffusers is no longer core (it caps huggingface-hub<2): the run is refused up front with the command."""
    import importlib.util

    import draccus
    import lerobot.envs  # noqa: F401 - registers --env.type choices
    import lerobot.policies  # noqa: F401 - registers --policy.type choices
    from support import TINY_TASKS, tiny_run_flags

    from lerobot_anchors.errors import ContinualConfigError
    from lerobot_anchors.train.entry import prepare_config
    from lerobot_anchors.train.pipeline_config import ContinualTrainPipelineConfig

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "diffusers" else real(name, *a))
    out = tmp_path / "run"
    cfg = draccus.parse(ContinualTrainPipelineConfig, args=tiny_run_flags(tiny_dataset, out, tasks=TINY_TASKS[:2], sampler="anchor"))
    with pytest.raises(ContinualConfigError) as err:
        prepare_config(cfg)
    assert "--policy.type=diffusion" in str(err.value)
    assert "pip install 'lerobot_policy_anchors[diffusion]'" in str(err.value)
    assert not out.exists()  # refused before anything was written
