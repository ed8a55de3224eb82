"""benchmarks/study.py: the competent CPU scale and the step-2 window reach every run, in their own folder."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def study():
    sys.path.insert(0, str(BENCH))
    try:
        yield importlib.import_module("study")
    finally:
        sys.path.remove(str(BENCH))


def _jobs(study, argv, tmp_path):
    args = study.parse_args(["--study", "baselines", "--only", "none,random@0.01,anchor20@0.01", *argv])
    scale = dict(study.SCALES[args.scale])
    conds, _ = study.conditions(args.study, "off")
    conds = {k: v for k, v in conds.items() if k in args.only.split(",")}
    tasks = study.SUITES[args.suite]
    jobs = study.build_jobs(args, scale, tasks, {t: t for t in tasks}, conds, tmp_path, "tag")
    return args, jobs


def test_cpu_scale_is_the_competent_configuration(study):
    cpu = study.SCALES["cpu"]
    assert (cpu["steps"], cpu["episodes"], cpu["eval_episodes"], cpu["batch_size"]) == (3000, 50, 100, 64)
    assert "--policy.down_dims=[32,64,128]" in cpu["policy"]


def test_disagreement_steps_reaches_every_run_and_defaults_to_the_studies_setting(study, tmp_path):
    argv = ["--orders=2", "--seeds=1", "--reference_seeds=0", "--disagreement_steps=2", "--disagreement_rule=heldout"]
    args, jobs = _jobs(study, argv, tmp_path)
    assert args.disagreement_steps == 2
    scale = study.SCALES["cpu"]
    assert study.run_tag(args, scale) == "s3000_b64_e50_ev100_ds2"
    args.disagreement_steps, args.conditioning, args.disagreement_rule = 0, "language", "top_share"
    assert study.run_tag(args, scale) == "s3000_b64_e50_ev100_cpu_language_top_share"
    assert len(jobs) == 6  # 3 conditions x 2 orders x 1 seed, no reference runs
    for meta in jobs.values():
        assert "--continual.miner.disagreement_steps=2" in meta["job"].args
        assert "--continual.miner.disagreement_threshold=heldout" in meta["job"].args
    args, jobs = _jobs(study, ["--orders=1", "--seeds=1", "--reference_seeds=0"], tmp_path)
    flags = [a for m in jobs.values() for a in m["job"].args if a.startswith("--continual.miner.disagreement_steps")]
    if study.DISAGREEMENT_STEPS:
        assert len(flags) == len(jobs) and flags[0].endswith(f"={study.DISAGREEMENT_STEPS}")
    else:
        assert not flags  # the whole chunk: the trainer's own default, no flag
    rule = f"--continual.miner.disagreement_threshold={study.DISAGREEMENT_RULE}"
    assert all(rule in m["job"].args for m in jobs.values())
    with pytest.raises(SystemExit):
        study.parse_args(["--study", "baselines", "--disagreement_steps=-1"])
