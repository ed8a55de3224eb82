"""Tiny, offline pi0 / pi0.5 / SmolVLA policies and a tiny camera dataset for the VLA adapter tests.

Everything here is test scaffolding, kept out of the library on purpose (lerobot-notes §3.4):

* **Tokenizers** are built in the test from a WordLevel vocabulary (specials, a few words, the numbers
  0-255 that pi0.5 writes the discretised state with) and saved to a local folder; nothing touches the hub.
* **SmolVLA** reads its VLM config and processor from ``config.vlm_model_name``, which may be a local folder:
  we write a tiny ``SmolVLMConfig`` (llama text 64-d x 4 layers, SigLIP vision 32-d x 1 layer, 64 px images,
  16 px patches, pixel-shuffle 2 -> 4 tokens per image) with its processor and tokenizer there.
* **pi0 / pi0.5** have no such hook: their Gemma sizes come from ``get_gemma_config`` (only ``gemma_300m`` /
  ``gemma_2b``), ``PaliGemmaWithExpertModel`` hard-codes the SigLIP widths (intermediate 4304, projection
  2048), a 257,152-token vocabulary and, in ``compute_layer_complete``, 8 attention heads. While the policy is
  built, :func:`tiny_paligemma` patches the module's ``get_gemma_config`` (64-d, 2 layers, 8 heads of 8) and
  ``CONFIG_MAPPING`` (a 32-d, 1-layer SigLIP with 8 px patches), and pins ``projection_dim``/``intermediate_size``
  of ``SiglipVisionConfig`` and ``vocab_size`` of ``GemmaConfig`` through their ``__setattr__`` (swapping the
  config class breaks ``AutoModel``). Everything is restored on exit.
* Their processors hard-code ``TokenizerProcessorStep(tokenizer_name="google/paligemma-3b-pt-224")`` in
  LeRobot 0.6.1; :func:`make_processors` builds LeRobot's own pipeline with that step given the local
  tokenizer object instead (on LeRobot 0.7, whose config has ``text_tokenizer_name``, the folder is passed).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

#: Two tasks in one scene: the instruction (and the background colour) says which way to push.
TASKS = ("push the block left", "push the block right")
DIRECTIONS = np.array([[-1.0, 0.5], [1.0, -0.5]], dtype=np.float32)  # task k's action: the other's negation
IMAGE_KEY = "observation.images.cam"
CHUNK = 8
MAX_DIM = 6  # max_state_dim = max_action_dim: state 4 and action 2 are padded, so padding is exercised
VOCAB_WORDS = [
    "Task", "State", "Action", ":", ",", ";", ".", "push", "the", "block", "left", "right", "up", "down",
]  # fmt: skip
TINY_VOCAB = 512  # pi0/pi0.5 vocabulary (instead of 257,152); the tokenizer's ids are all below it


# ----------------------------------------------------------------------------------------------------------
# tokenizers and the SmolVLM folder
# ----------------------------------------------------------------------------------------------------------
SMOLVLM_SPECIALS = {
    "image_token": "<image>",
    "fake_image_token": "<fake_token_around_image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}


def make_tokenizer(folder: Path, smolvlm: bool = False):
    """A ``PreTrainedTokenizerFast`` (WordLevel, whitespace pre-tokenizer) saved to ``folder`` and returned."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    specials = ["<pad>", "<unk>", "<bos>", "<eos>"] + (list(SMOLVLM_SPECIALS.values()) if smolvlm else [])
    tokens = specials + VOCAB_WORDS + [str(i) for i in range(256)]
    tok = Tokenizer(models.WordLevel(vocab={t: i for i, t in enumerate(tokens)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    extra = {"extra_special_tokens": dict(SMOLVLM_SPECIALS)} if smolvlm else {}
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token="<pad>",
        unk_token="<unk>",
        bos_token="<bos>",
        eos_token="<eos>",
        **extra,
    )
    folder.mkdir(parents=True, exist_ok=True)
    fast.save_pretrained(folder)
    return fast


def make_smolvlm_folder(folder: Path) -> Path:
    """Write a tiny SmolVLM (config, processor, tokenizer) to ``folder``: SmolVLA's ``vlm_model_name``."""
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    tok = make_tokenizer(folder, smolvlm=True)
    SmolVLMConfig(
        text_config={
            "model_type": "llama",
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 4,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 16,
            "vocab_size": len(tok),
        },
        vision_config={
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 1,
            "num_attention_heads": 2,
            "image_size": 64,
            "patch_size": 16,
        },
        scale_factor=2,
        image_token_id=tok.convert_tokens_to_ids(SMOLVLM_SPECIALS["image_token"]),
    ).save_pretrained(folder)
    image_processor = SmolVLMImageProcessor(
        do_resize=False,
        do_image_splitting=False,
        size={"longest_edge": 64},
        max_image_size={"longest_edge": 64},
    )
    SmolVLMProcessor(
        image_processor=image_processor,
        tokenizer=tok,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=4,
    ).save_pretrained(folder)
    return folder


# ----------------------------------------------------------------------------------------------------------
# tiny pi0 / pi0.5
# ----------------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _pin_setattr(cls: type, pins: dict[str, Any]) -> Iterator[None]:
    original = cls.__setattr__

    def pinned(self, name, value):
        original(self, name, pins.get(name, value))

    cls.__setattr__ = pinned
    try:
        yield
    finally:
        cls.__setattr__ = original


class _ConfigMappingShim:
    """``CONFIG_MAPPING`` stand-in: ``["paligemma"]()`` gives a PaliGemma config with a tiny SigLIP."""

    def __init__(self, real: Any) -> None:
        self.real = real

    def __getitem__(self, key: str) -> Any:
        if key != "paligemma":
            return self.real[key]
        factory = self.real[key]

        def make(**kwargs):
            vision = {
                "hidden_size": 32,
                "intermediate_size": 64,
                "num_hidden_layers": 1,
                "num_attention_heads": 2,
                "patch_size": 8,
                "projection_dim": 64,
            }
            return factory(vision_config=vision, **kwargs)

        return make


@contextlib.contextmanager
def tiny_paligemma(policy_type: str) -> Iterator[None]:
    """While active, pi0/pi0.5 (``policy_type``) build a ~0.3M-parameter PaliGemma + expert (see module doc)."""
    from transformers import GemmaConfig, SiglipVisionConfig

    modeling = importlib.import_module(f"lerobot.policies.{policy_type}.modeling_{policy_type}")
    gemma = modeling.GemmaConfig

    def tiny_gemma(_variant: str):
        return gemma(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=8)

    saved = {name: getattr(modeling, name) for name in ("get_gemma_config", "CONFIG_MAPPING")}
    modeling.get_gemma_config = tiny_gemma
    modeling.CONFIG_MAPPING = _ConfigMappingShim(saved["CONFIG_MAPPING"])
    try:
        with (
            _pin_setattr(SiglipVisionConfig, {"projection_dim": 64, "intermediate_size": 64}),
            _pin_setattr(GemmaConfig, {"vocab_size": TINY_VOCAB}),
        ):
            yield
    finally:
        for name, value in saved.items():
            setattr(modeling, name, value)


# ----------------------------------------------------------------------------------------------------------
# dataset
# ----------------------------------------------------------------------------------------------------------
def write_camera_dataset(
    root: Path, repo_id: str = "local/vla_tiny", episodes_per_task: int = 3, length: int = 16
):
    """A real LeRobot v3 dataset: a 32 px camera, state (4), action (2), two language tasks.

    Each task pushes a block one way (``DIRECTIONS``; the two are each other's negation, so a flipped label
    is the *other* task's action and only a policy that reads the instruction or the image can tell). The
    image shows the block on a background whose colour depends on the task.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        IMAGE_KEY: {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for ep in range(episodes_per_task * len(TASKS)):
        k = ep % len(TASKS)
        pos = rng.uniform(-0.3, 0.3, 2).astype(np.float32)
        for _ in range(length):
            act = (DIRECTIONS[k] + rng.normal(0, 0.05, 2)).astype(np.float32)
            img = np.zeros((32, 32, 3), np.uint8)
            img[..., 2 * k] = 160  # red background: left, blue: right
            r, c = (np.clip((pos + 1) * 16, 2, 29)).astype(int)
            img[r - 2 : r + 2, c - 2 : c + 2] = 255
            ds.add_frame(
                {
                    "observation.state": np.r_[pos, act].astype(np.float32),
                    IMAGE_KEY: img,
                    "action": act,
                    "task": TASKS[k],
                }
            )
            pos = np.clip(pos + 0.05 * act, -0.9, 0.9).astype(np.float32)
        ds.save_episode()
    ds.finalize()
    return ds


# ----------------------------------------------------------------------------------------------------------
# configs, policies, processors
# ----------------------------------------------------------------------------------------------------------
def make_config(policy_type: str, assets: Path, **overrides):
    """Tiny config of ``policy_type`` (``pi0``, ``pi05``, ``smolvla``); ``assets`` holds tokenizer folders."""
    common = {
        "chunk_size": CHUNK,
        "n_action_steps": CHUNK,
        "max_state_dim": MAX_DIM,
        "max_action_dim": MAX_DIM,
    }
    common["device"] = "cpu"
    common["push_to_hub"] = False
    if policy_type == "smolvla":
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

        folder = assets / "smolvlm"
        if not (folder / "config.json").exists():
            make_smolvlm_folder(folder)
        kw = {
            "vlm_model_name": str(folder),
            "load_vlm_weights": False,
            "num_vlm_layers": 4,
            "resize_imgs_with_padding": (64, 64),
            "tokenizer_max_length": 32,
        }
        return SmolVLAConfig(**{**common, **kw, **overrides})
    if policy_type == "pi0":
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as cls
    elif policy_type == "pi05":
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as cls
    else:
        raise ValueError(f"unknown VLA policy type {policy_type!r}")
    kw = {"image_resolution": (32, 32), "tokenizer_max_length": 24 if policy_type == "pi0" else 40}
    if policy_type == "pi05":
        # pi0.5 defaults to QUANTILES, but LeRobot's per-episode quantile estimates on a 32-frame dataset are
        # far too narrow (q01..q99 of the action ~ +-0.09 for a +-1 range), which blows the normalised
        # values up ~10x. MIN_MAX keeps the state in [-1, 1] for the prompt's 256-bin discretisation.
        from lerobot.configs import NormalizationMode

        kw["normalization_mapping"] = {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    names = {f.name for f in dataclasses.fields(cls)}
    if "text_tokenizer_name" in names:  # LeRobot 0.7: the tokenizer is a config field
        kw["text_tokenizer_name"] = str(paligemma_tokenizer_folder(assets))
    return cls(**{**common, **kw, **overrides})


def paligemma_tokenizer_folder(assets: Path) -> Path:
    folder = assets / "paligemma_tok"
    if not (folder / "tokenizer.json").exists():
        make_tokenizer(folder)
    return folder


def make_vla_policy(cfg, ds_meta, seed: int = 0):
    """``make_policy`` with the tiny-size patches active for pi0/pi0.5; random weights from ``seed``."""
    from lerobot.policies.factory import make_policy

    torch.manual_seed(seed)
    ctx = tiny_paligemma(cfg.type) if cfg.type in ("pi0", "pi05") else contextlib.nullcontext()
    with ctx:
        return make_policy(cfg, ds_meta=ds_meta)


@contextlib.contextmanager
def _local_tokenizer_step(policy_type: str, tokenizer) -> Iterator[None]:
    """Make ``processor_<type>.TokenizerProcessorStep`` use ``tokenizer`` instead of its hub name."""
    module = importlib.import_module(f"lerobot.policies.{policy_type}.processor_{policy_type}")
    real = module.TokenizerProcessorStep

    def local_step(*args, **kwargs):
        kwargs.pop("tokenizer_name", None)
        return real(*args, tokenizer=tokenizer, **kwargs)

    module.TokenizerProcessorStep = local_step
    try:
        yield
    finally:
        module.TokenizerProcessorStep = real


def make_processors(cfg, dataset_stats, assets: Path):
    """LeRobot's own pre/post-processor pipelines for ``cfg``, with the tokenizer read from local files."""
    from lerobot.policies.factory import make_pre_post_processors

    if cfg.type == "smolvla" or hasattr(cfg, "text_tokenizer_name"):
        return make_pre_post_processors(cfg, dataset_stats=dataset_stats)
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(paligemma_tokenizer_folder(assets))
    with _local_tokenizer_step(cfg.type, tokenizer):
        return make_pre_post_processors(cfg, dataset_stats=dataset_stats)


def load(root: Path, repo_id: str, policy_type: str, assets: Path, seed: int = 0, **overrides):
    """(dataset with the policy's windows, policy, preprocessor) for a tiny ``policy_type``."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg = make_config(policy_type, assets, **overrides)
    meta = LeRobotDataset(repo_id, root=root, video_backend="pyav").meta
    ds = LeRobotDataset(
        repo_id, root=root, video_backend="pyav", delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    policy = make_vla_policy(cfg, meta, seed=seed)
    pre, _ = make_processors(cfg, meta.stats, assets)
    return ds, policy, pre


def preprocess(ds, pre, indices) -> dict:
    """Collate ``ds[i]`` and run the policy's preprocessor (uint8 images are already float in [0, 1])."""
    from lerobot_anchors.adapters.encode import uint8_images_to_float

    return pre(uint8_images_to_float(dict(torch.utils.data.default_collate([ds[int(i)] for i in indices]))))


def train_briefly(policy, batch: dict, steps: int, lr: float = 3e-3, batch_size: int = 16, seed: int = 0):
    """A few Adam steps of the policy's own loss on rows of ``batch`` (a preprocessed dataset batch).

    The same policy whatever ran before: the rows come from a generator seeded with ``seed``, and the
    policy's own noise and time draws (``forward`` samples them from the global RNG) from the global RNG
    seeded with ``seed`` inside ``torch.random.fork_rng``, so the caller's global RNG state is left as it was.
    """
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    gen = torch.Generator().manual_seed(seed)
    n = len(batch["action"])
    policy.train()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for _ in range(steps):
            rows = torch.randint(0, n, (batch_size,), generator=gen)
            sub = {k: v[rows] for k, v in batch.items() if isinstance(v, torch.Tensor)}
            loss, _ = policy.forward(sub)
            opt.zero_grad()
            loss.backward()
            opt.step()
    policy.eval()
    return policy


def cache_paligemma_tokenizer(hub_cache: Path, repo_id: str = "google/paligemma-3b-pt-224") -> Path:
    """Put the tiny tokenizer into a Hugging Face hub cache folder under pi0/pi0.5's hard-coded name.

    For runs that build the processors themselves (``lerobot-train``, in-process or as a subprocess): with
    ``HF_HUB_CACHE=<hub_cache>`` (or ``HF_HOME=<dir>`` and ``hub_cache=<dir>/hub``) and ``HF_HUB_OFFLINE=1``,
    ``AutoTokenizer.from_pretrained(repo_id)`` then resolves offline to these files.
    """
    commit = "0" * 40
    repo = hub_cache / f"models--{repo_id.replace('/', '--')}"
    snapshot = repo / "snapshots" / commit
    make_tokenizer(snapshot)
    (snapshot / "config.json").write_text("{}")  # AutoTokenizer reads a config first; offline it must exist
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(commit)
    return snapshot
