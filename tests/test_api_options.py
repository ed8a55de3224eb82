"""The Python API's options are ``ContinualConfig``'s own fields (``lerobot_anchors.api``).

``ContinualReplay`` builds its ``ContinualConfig`` from keywords named like the config's fields (plus the
older names ``budget``, ``unit``, ``options``), with the config's defaults: a new ``--continual.*`` field
is an option of the API without a second definition. These unit tests read no dataset: every config
field is accepted (or, where the user's loop owns it, refused with what to do instead), unknown names and
double settings are refused naming them, and the docstring lists every field.
"""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path

import pytest

from lerobot_anchors.api import (
    API_DEFAULTS,
    ARGUMENT_FIELDS,
    KEYWORD_FIELDS,
    LOOP_FIELDS,
    ContinualReplay,
    continual_config,
    option_names,
)
from lerobot_anchors.config import BufferConfig, ContinualConfig, ContinualEvalConfig, MinerConfig
from lerobot_anchors.errors import ContinualConfigError


def _default(f: dataclasses.Field):
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def test_every_config_field_is_an_option_with_the_config_default():
    """Each field passed by name (a group as its dataclass and as a dict) gives the config that field set,
    with every other value at the config's default; the loop-owned fields are refused with their reason,
    ``datasets`` is the constructor's own argument."""
    params = inspect.signature(ContinualReplay.__init__).parameters
    for f in dataclasses.fields(ContinualConfig):
        name, default = f.name, _default(f)
        if name in ARGUMENT_FIELDS:
            assert ARGUMENT_FIELDS[name] in params
            continue
        assert name in option_names()
        if name in LOOP_FIELDS:
            with pytest.raises(
                ContinualConfigError, match=f"{name}= \\(--continual.{name}\\) is not a ContinualReplay"
            ):
                continual_config(**{name: default})
            continue
        given = [default]
        if dataclasses.is_dataclass(default):
            given.append({g.name: getattr(default, g.name) for g in dataclasses.fields(default)})
            given.append({})
        for value in given:
            cc = continual_config(**{name: value})
            assert isinstance(cc, ContinualConfig)
            assert getattr(cc, name) == default, name
    # nothing else is an option, and nothing of the config is missing
    fields = {f.name for f in dataclasses.fields(ContinualConfig)}
    assert set(option_names()) == (fields - set(ARGUMENT_FIELDS)) | set(KEYWORD_FIELDS)


def test_defaults_are_the_configs_but_the_api_defaults():
    cc = continual_config()
    want = ContinualConfig(**API_DEFAULTS, eval=ContinualEvalConfig(enable=False))
    assert cc == want
    cli_default = _default(next(f for f in dataclasses.fields(ContinualConfig) if f.name == "sampler"))
    assert cc.sampler == "anchor" != cli_default
    assert cc.eval.enable is False  # no simulator is rolled out by the API


def test_a_changed_field_reaches_the_config():
    """A value away from the default reaches the field it names, at every level."""
    cc = continual_config(
        sampler="random", tasks=("a", "b"), order_seed=2, replay_share=0.25, heldout_episodes=2,
        in_memory=0, in_memory_limit_gb=3.0, video_cache="memmap", buffer={"budget": 7, "unit": "frames"},
        miner={"k": 3, "index": "flat"},
    )  # fmt: skip
    assert (cc.sampler, cc.tasks, cc.order_seed, cc.replay_share, cc.heldout_episodes) == (
        "random", ["a", "b"], 2, 0.25, 2,
    )  # fmt: skip
    assert cc.in_memory is False and cc.in_memory_limit_gb == 3.0 and cc.video_cache == "memmap"
    assert (cc.buffer.budget, cc.buffer.unit, cc.miner.k, cc.miner.index) == (7, "frames", 3, "flat")
    assert cc.miner.batch_size == MinerConfig().batch_size
    anchor = continual_config(anchor={"anchor_share": 0.4})
    assert anchor.anchor.anchor_share == 0.4


def test_todays_keyword_names_map_onto_the_config():
    cc = continual_config(budget=0.3, unit="fraction", options={"anchor_share": 0.3})
    assert cc.buffer == BufferConfig(budget=0.3, unit="fraction") and cc.anchor.anchor_share == 0.3
    assert continual_config(sampler="mir", options={"candidates": 2}).mir.candidates == 2
    assert continual_config(options={}) == continual_config()  # empty: nothing set, as before
    opts = type(continual_config().anchor)(anchor_share=0.1)  # the strategy's Options dataclass
    assert continual_config(options=opts).anchor == opts and continual_config(anchor=opts).anchor == opts
    mine = MinerConfig(k=4)
    cc = continual_config(miner=mine)
    cc.miner.k = 9  # a copy: the caller's MinerConfig is not the run's
    assert mine.k == 4


def test_unknown_twice_set_and_mistyped_options_are_refused_naming_them():
    with pytest.raises(ContinualConfigError, match="no option\\(s\\) \\['kk'\\].*budget.*miner.*sampler"):
        continual_config(kk=3)
    with pytest.raises(ContinualConfigError, match="miner has no option\\(s\\) \\['kk'\\]"):
        continual_config(miner={"kk": 3})
    with pytest.raises(ContinualConfigError, match="\\[.budget.\\] and buffer= both set buffer"):
        continual_config(budget=0.1, buffer={"unit": "frames"})
    with pytest.raises(ContinualConfigError, match="options= and anchor= both"):
        continual_config(options={"anchor_share": 0.1}, anchor={"anchor_share": 0.2})
    with pytest.raises(ContinualConfigError, match="sampler 'random' has no options"):
        continual_config(sampler="random", options={"anchor_share": 0.2})
    with pytest.raises(ContinualConfigError, match="--continual.sampler='nope'"):
        continual_config(sampler="nope", options={"x": 1})
    with pytest.raises(
        ContinualConfigError, match="miner= must be a dict of --continual.miner.\\* fields or a MinerConfig"
    ):
        continual_config(miner=3)
    with pytest.raises(ContinualConfigError, match="one string"):
        continual_config(tasks="push left")
    with pytest.raises(ContinualConfigError, match="steps_per_task.*dataloader\\(n, num_batches"):
        continual_config(steps_per_task=10)


def test_the_constructor_refuses_an_unknown_option_before_reading_anything(tmp_path):
    """Nothing passed is ignored: a misspelt keyword fails naming it, before any dataset is opened."""
    missing = f"local/none@{tmp_path / 'no_such_dataset'}"
    with pytest.raises(ContinualConfigError, match="no option\\(s\\) \\['budgett'\\]"):
        ContinualReplay(object(), [missing], budgett=0.1)
    with pytest.raises(ContinualConfigError, match="buffer.source=.*lerobot-train's"):
        ContinualReplay(object(), [missing], buffer={"source": "me/buffer"})


def test_the_docstring_lists_every_option():
    doc = ContinualReplay.__doc__
    for f in dataclasses.fields(ContinualConfig):
        assert f"        {f.name}" in doc, f.name
    for sub in dataclasses.fields(MinerConfig):
        assert f"{sub.name}=" in doc, sub.name
    for key in KEYWORD_FIELDS:
        assert f"        {key}: sets" in doc
    assert "Share of each batch drawn from the replay buffer" in doc  # the config's help text


def test_parse_repo_at_root():
    from lerobot_anchors.train.sources import parse_repo_at_root

    assert parse_repo_at_root("me/kitchen", flag="--x") == ("me/kitchen", None)
    assert parse_repo_at_root("me/kitchen@data/k@1", flag="--x") == ("me/kitchen", Path("data/k@1"))
    with pytest.raises(ContinualConfigError, match="--continual.datasets entry 'me/k@' has an empty root"):
        parse_repo_at_root("me/k@", flag="--continual.datasets")
    with pytest.raises(ContinualConfigError, match="datasets entry '@data' has an empty repo id"):
        parse_repo_at_root("@data", flag="datasets")
