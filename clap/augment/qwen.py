"""Qwen-Image-Edit as an ``ImageEditor``: the cameras of one timestamp edited into rain or dusk in one batch.

It wraps diffusers' ``QwenImageEditPipeline``, which takes a list of images and prompts in one call; the Plus
pipeline (Qwen-Image-Edit-2509/2511) raises for a batch above one, so it is refused here. The pipeline resizes its
input to about 1 MP (1920x1080 -> 1376x768) and returns that size; the edit is resized back to each source size.

Weights load only from a local folder a user provides (``local_files_only``), part by part, so nothing depends on
the folder's ``model_index.json`` naming importable classes. The processor is Qwen2-VL's without its video half:
transformers' video processor needs torchvision, which this project does not install, and the edit pipeline only
ever passes images. torch, transformers and diffusers are imported inside the functions that use them, so
importing this module costs what numpy and yaml cost.
"""

from __future__ import annotations

import functools
import json
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clap.augment.instructions import EditInstructions, load_instructions
from clap.augment.presets import Preset
from clap.errors import ClapError
from clap.hashing import file_digest, stable_hash

PIPELINE_CLASS = "QwenImageEditPipeline"
# the model card's recipe (Qwen/Qwen-Image-Edit): 50 steps with true CFG at 4
DEFAULT_STEPS, DEFAULT_CFG = 50, 4.0
# a Lightning LoRA (lightx2v/Qwen-Image-Lightning) is distilled for few steps without CFG; the scheduler settings
# diffusers' QwenImage docs give for it: a time shift of log(3) whatever the sequence length, applied exponentially
LIGHTNING_STEPS, LIGHTNING_CFG = 8, 1.0
LIGHTNING_SCHEDULER = {"base_image_seq_len": 256, "base_shift": math.log(3), "max_image_seq_len": 8192,
                       "max_shift": math.log(3), "shift": 1.0, "shift_terminal": None, "time_shift_type": "exponential",
                       "use_dynamic_shifting": True}
# what decides the pixels between the source and the pipeline and back: the pipeline's own ~1 MP working size, the
# image processor the text encoder sees the image through, and the resampling back to the source size. Bump it
# when any of them changes (it is part of the fingerprint).
SIZE_POLICY = "pipeline-1mp/pil-image-processor/cv2-area-down-cubic-up/v1"
# each part of the pipeline: the files that must be in its subfolder (any one of a tuple will do: the Hub's folder
# has processor/preprocessor_config.json, transformers 5 saves the image processor inside processor_config.json)
REQUIRED_FILES = {
    "scheduler": ("scheduler_config.json",),
    "vae": ("config.json",),
    "transformer": ("config.json",),
    "text_encoder": ("config.json",),
    "tokenizer": (("tokenizer.json", "vocab.json"),),
    "processor": (("preprocessor_config.json", "processor_config.json"), ("tokenizer.json", "vocab.json")),
}
WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth", ".gguf")
WEIGHTED_PARTS = ("vae", "transformer", "text_encoder")
SAMPLE_BYTES = 1 << 16  # read from the start, middle and end of each weight file for the digest


@dataclass(frozen=True, slots=True)
class QwenEditSettings:
    """How each edit runs: denoising steps and the true-CFG scale (CFG runs only above 1, with a negative prompt)."""

    steps: int = DEFAULT_STEPS
    true_cfg_scale: float = DEFAULT_CFG

    def __post_init__(self):
        if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < 1:
            raise ClapError(f"steps must be a positive integer, got {self.steps!r}")
        if not isinstance(self.true_cfg_scale, (int, float)) or isinstance(self.true_cfg_scale, bool) \
                or not self.true_cfg_scale >= 1.0:
            raise ClapError(f"true_cfg_scale must be a number >= 1 (1 turns CFG off), got {self.true_cfg_scale!r}")

    @property
    def uses_cfg(self) -> bool:
        return self.true_cfg_scale > 1.0


# ---------------------------------------------------------------------------------------------------- the parts
@functools.cache
def _image_only_processor_class():
    """``Qwen2VLProcessor`` with only an image processor and a tokenizer (a class built on first use so that
    importing this module does not import transformers)."""
    from transformers import Qwen2VLProcessor

    class ImageOnlyQwen2VLProcessor(Qwen2VLProcessor):
        # ProcessorMixin reads a processor's parts from its __init__ signature: no video_processor argument here
        def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
            super().__init__(image_processor, tokenizer, None, chat_template=chat_template, **kwargs)

    ImageOnlyQwen2VLProcessor.__module__ = __name__
    return ImageOnlyQwen2VLProcessor


def image_only_processor(image_processor, tokenizer):
    """The processor the edit pipeline encodes its prompt and image with, without a video processor."""
    return _image_only_processor_class()(image_processor=image_processor, tokenizer=tokenizer)


def check_model_dir(model_dir: str | Path) -> dict:
    """The ``model_index.json`` of a local Qwen-Image-Edit pipeline folder, after checking every part is there."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ClapError(f"Qwen-Image-Edit model folder {model_dir} does not exist (give the local folder of "
                        f"Qwen/Qwen-Image-Edit; nothing is downloaded)")
    index_file = model_dir / "model_index.json"
    if not index_file.is_file():
        raise ClapError(f"{model_dir} is not a diffusers pipeline folder: it has no model_index.json (expected "
                        f"Qwen/Qwen-Image-Edit as downloaded, with the subfolders {', '.join(REQUIRED_FILES)})")
    try:
        index = json.loads(index_file.read_text())
    except json.JSONDecodeError as exc:
        raise ClapError(f"{index_file}: not valid JSON ({exc})") from None
    class_name = index.get("_class_name") if isinstance(index, dict) else None
    if class_name != PIPELINE_CLASS:
        hint = (" (the Plus pipeline of Qwen-Image-Edit-2509/2511 refuses batches of more than one image, and the "
                "cameras of a timestamp are edited in one batch)" if class_name == "QwenImageEditPlusPipeline" else "")
        raise ClapError(f"{index_file}: expected a {PIPELINE_CLASS} folder, it holds a {class_name!r}{hint}")
    missing = []
    for part, files in REQUIRED_FILES.items():
        folder = model_dir / part
        if not folder.is_dir():
            missing.append(f"{part}/")
            continue
        for need in files:
            options = need if isinstance(need, tuple) else (need,)
            if not any((folder / name).is_file() for name in options):
                missing.append(" or ".join(f"{part}/{name}" for name in options))
        if part in WEIGHTED_PARTS and not _weight_files(folder):
            missing.append(f"{part}/ weights ({' or '.join('*' + s for s in WEIGHT_SUFFIXES)})")
    if missing:
        raise ClapError(f"{model_dir} is not a complete {PIPELINE_CLASS} folder: missing {', '.join(missing)}")
    return index


def _weight_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.name.endswith(WEIGHT_SUFFIXES))


def _sampled_digest(path: Path) -> dict:
    """Name, size and three 64 KiB samples of a weight file: a retrained checkpoint of the same architecture has
    the same names and sizes but not the same bytes, and this reads 192 KiB of a multi-gigabyte shard."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        samples = []
        for offset in sorted({0, max(0, size // 2 - SAMPLE_BYTES // 2), max(0, size - SAMPLE_BYTES)}):
            fh.seek(offset)
            samples.append(fh.read(SAMPLE_BYTES).hex())
    return {"size": size, "samples": stable_hash(samples, length=32)}


def model_digest(model_dir: str | Path) -> str:
    """A digest of a pipeline folder without reading its ~58 GB: the bytes of model_index.json and of every
    config, tokenizer and processor file, and each weight file's name, size and sampled bytes."""
    model_dir = Path(model_dir)
    check_model_dir(model_dir)
    entries = {"model_index.json": file_digest(model_dir / "model_index.json")}
    for part in REQUIRED_FILES:
        for path in sorted(p for p in (model_dir / part).rglob("*") if p.is_file()):
            key = path.relative_to(model_dir).as_posix()
            entries[key] = _sampled_digest(path) if path.name.endswith(WEIGHT_SUFFIXES) else file_digest(path)
    return stable_hash(entries)


def load_pipeline(model_dir: str | Path, device: str, dtype=None):
    """The ``QwenImageEditPipeline`` of a checked local folder on ``device``, each part loaded from its subfolder."""
    import torch
    from diffusers import (AutoencoderKLQwenImage, FlowMatchEulerDiscreteScheduler, QwenImageEditPipeline,
                           QwenImageTransformer2DModel)
    from transformers import Qwen2_5_VLForConditionalGeneration, Qwen2Tokenizer
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    model_dir = Path(model_dir)
    check_model_dir(model_dir)
    if dtype is None:
        # bf16 is what the weights ship in and what fits one 80 GB GPU; the CPU has no fast bf16 path
        dtype = torch.bfloat16 if str(device).startswith("cuda") else torch.float32
    local = {"local_files_only": True}
    pipeline = QwenImageEditPipeline(
        scheduler=FlowMatchEulerDiscreteScheduler.from_pretrained(model_dir / "scheduler", **local),
        vae=AutoencoderKLQwenImage.from_pretrained(model_dir / "vae", torch_dtype=dtype, **local),
        text_encoder=Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir / "text_encoder", dtype=dtype,
                                                                        **local),
        tokenizer=Qwen2Tokenizer.from_pretrained(model_dir / "tokenizer", **local),
        processor=image_only_processor(Qwen2VLImageProcessorPil.from_pretrained(model_dir / "processor", **local),
                                       Qwen2Tokenizer.from_pretrained(model_dir / "processor", **local)),
        transformer=QwenImageTransformer2DModel.from_pretrained(model_dir / "transformer", torch_dtype=dtype,
                                                                **local),
    )
    return pipeline.to(device)


def load_lightning_lora(pipeline, lora: str | Path) -> str:
    """Loads a Lightning LoRA file into ``pipeline`` and switches its scheduler to the LoRA's time shift; returns
    the file's digest."""
    lora = Path(lora)
    if not lora.is_file() or lora.suffix != ".safetensors":
        raise ClapError(f"LoRA {lora}: expected an existing .safetensors file (e.g. Qwen-Image-Lightning-8steps)")
    import importlib.util

    from diffusers import FlowMatchEulerDiscreteScheduler

    # diffusers loads LoRAs through peft, which this project does not depend on: say so before diffusers does
    if importlib.util.find_spec("peft") is None:
        raise ClapError(f"loading the LoRA {lora} needs the peft package, which is not installed")

    pipeline.load_lora_weights(str(lora.parent), weight_name=lora.name)
    pipeline.scheduler = FlowMatchEulerDiscreteScheduler.from_config(pipeline.scheduler.config, **LIGHTNING_SCHEDULER)
    return file_digest(lora)


# --------------------------------------------------------------------------------------------------- the editor
class QwenImageEditor:
    """Edits the cameras of one timestamp with Qwen-Image-Edit: one pipeline call per image size (one call for a
    rig whose cameras share a size), each image with its own generator seed.

    ``model`` names the weights (``model_digest`` of the folder for ``from_pretrained``); ``lora`` is the digest
    of a LoRA already loaded into ``pipeline``, or None.
    """

    name = "qwen"
    reads_instructions = True

    @property
    def instructions_digest(self) -> str:
        return self.instructions.digest

    def __init__(self, pipeline, *, model: str, settings: QwenEditSettings = QwenEditSettings(),
                 lora: str | None = None, instructions: EditInstructions | None = None):
        self.pipeline = pipeline
        self._model = model
        self.settings = settings
        self.lora = lora
        self.instructions = instructions if instructions is not None else load_instructions()
        pipeline.set_progress_bar_config(disable=True)  # scheduled runs' logs stay clean
        # one editor serves every roadblock task of a process (clap.augment.editors), and a diffusers pipeline
        # keeps per-call state (the scheduler's timesteps, the current step) on itself: one call at a time
        self._lock = threading.Lock()

    @classmethod
    def from_pretrained(cls, model_dir: str | Path, *, device: str, dtype=None, steps: int | None = None,
                        true_cfg_scale: float | None = None, lora: str | Path | None = None,
                        instructions: EditInstructions | None = None) -> "QwenImageEditor":
        """The editor over a local Qwen-Image-Edit folder on ``device`` ("cuda" or "cpu"; bf16 on a GPU, float32
        on the CPU unless ``dtype`` says otherwise). Steps and CFG default to the model card's 50 and 4, or to
        Lightning's 8 and 1 when ``lora`` names a Lightning LoRA file."""
        pipeline = load_pipeline(model_dir, device, dtype)
        lora_digest = load_lightning_lora(pipeline, lora) if lora is not None else None
        settings = QwenEditSettings(
            steps=steps if steps is not None else (LIGHTNING_STEPS if lora else DEFAULT_STEPS),
            true_cfg_scale=true_cfg_scale if true_cfg_scale is not None else (LIGHTNING_CFG if lora else DEFAULT_CFG))
        return cls(pipeline, model=model_digest(model_dir), settings=settings, lora=lora_digest,
                   instructions=instructions)

    @property
    def model(self) -> str:
        return self._model

    def fingerprint(self) -> str:
        return stable_hash(self.name, self._model, self.settings, self.lora, SIZE_POLICY, self.instructions.digest)

    def edit(self, images: Sequence[np.ndarray], preset: Preset, seeds: Sequence[int]) -> list[np.ndarray]:
        images, seeds = list(images), [int(s) for s in seeds]
        if len(images) != len(seeds):
            raise ValueError(f"{len(images)} images but {len(seeds)} seeds: the editor needs one seed per image")
        for i, image in enumerate(images):
            if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3
                    and image.shape[2] == 3):
                got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
                raise ValueError(f"image {i}: expected a BGR uint8 array (H, W, 3), got {got}")
        instruction = self.instructions.instruction(preset.condition)
        # the pipeline resizes a whole batch to the first image's aspect ratio, so cameras of another size go in
        # their own call rather than stretched
        by_size: dict[tuple[int, int], list[int]] = {}
        for i, image in enumerate(images):
            by_size.setdefault(image.shape[:2], []).append(i)
        out: list[Any] = [None] * len(images)
        for rows in by_size.values():
            edited = self._edit_batch([images[i] for i in rows], [seeds[i] for i in rows], instruction)
            for i, image in zip(rows, edited):
                out[i] = image
        return out

    def _edit_batch(self, images: list[np.ndarray], seeds: list[int], instruction: str) -> list[np.ndarray]:
        """One pipeline call for images of one size: BGR uint8 in, BGR uint8 of the same size out."""
        import cv2
        import torch
        from PIL import Image

        n = len(images)
        # CPU generators: randn_tensor draws each image's noise on the CPU and moves it, so a seed means the same
        # starting noise on every device, and each image's noise is its own whatever the batch holds
        generators = [torch.Generator("cpu").manual_seed(s) for s in seeds]
        cfg = {"negative_prompt": [self.instructions.negative] * n} if self.settings.uses_cfg else {}
        rgb_images = [Image.fromarray(np.ascontiguousarray(im[..., ::-1])) for im in images]
        with self._lock:
            result = self.pipeline(image=rgb_images, prompt=[instruction] * n,
                                   true_cfg_scale=self.settings.true_cfg_scale,
                                   num_inference_steps=self.settings.steps, generator=generators, output_type="np",
                                   **cfg)
        edited = np.asarray(result.images)  # (n, h', w', 3) RGB floats in [0, 1] at the pipeline's working size
        if not np.isfinite(edited).all():
            raise ClapError(f"Qwen-Image-Edit returned non-finite pixels for seeds {seeds} (an overflow in "
                            f"{self.pipeline.transformer.dtype}, or broken weights)")
        h, w = images[0].shape[:2]
        # shrinking averages (INTER_AREA); enlarging 1376x768 back to 1920x1080 interpolates (INTER_CUBIC)
        shrinking = h * w < edited.shape[1] * edited.shape[2]
        interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_CUBIC
        out = []
        for rgb in edited:
            rgb8 = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
            if rgb8.shape[:2] != (h, w):
                rgb8 = cv2.resize(rgb8, (w, h), interpolation=interpolation)
            out.append(np.ascontiguousarray(rgb8[..., ::-1]))
        return out
