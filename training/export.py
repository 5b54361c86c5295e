"""Export TrajNet to ONNX: ``python -m training.export CHECKPOINT OUT.onnx``.

The ONNX contract (read by :class:`ddso.priors.TrajNetPrior`):

* input ``frames``: float32 ``(1, 2, H, W)``, H × W the canonical camera's size (fixed);
  channel 0 the previous frame I_{t−1}, channel 1 the current frame I_t; gray, warped to the
  canonical camera (:func:`ddso.priors.to_canonical`), in 0..255 units. The normalization
  ``(x / 255 − 0.45) / 0.225`` is inside the graph.
* outputs ``pose``: float32 ``(1, 6)`` = ``(rx, ry, rz, tx, ty, tz)`` of ``T_{t,t−1}`` (maps
  points from camera t−1 into camera t; axis-angle in radians, translation in the training's
  arbitrary scale), and ``T_cur_prev``: float32 ``(1, 4, 4)``, the same transform as a matrix.
* ``metadata_props``: ``ddso.model = trajnet``, ``ddso.format_version``, the canonical camera
  (``ddso.input_width``, ``ddso.input_height``, ``ddso.focal_fraction``, ``ddso.focal``,
  ``ddso.cx``, ``ddso.cy``, ``ddso.padding``), ``ddso.input_order``, ``ddso.input_range``,
  ``ddso.normalization``, ``ddso.output``, ``ddso.exporter`` and ``ddso.training`` (JSON: the
  checkpoint's iteration, data and loss weights).

Opset 18, one self-contained file, written by the dynamo exporter
(``torch.onnx.export(..., dynamo=True)``); if that fails, the TorchScript exporter is used and
``ddso.exporter`` says so. After writing, the file is checked with onnxruntime against torch on
random inputs (``--no-check`` skips it).
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import sys
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn as nn

from ddso.priors import METADATA_PREFIX, MODEL_FORMAT_VERSION, CanonicalCamera

from .geometry import pose_vec_to_mat
from .models import IMAGE_MEAN, IMAGE_STD, TrajNet

__all__ = ["ExportedTrajNet", "export_trajnet", "export_checkpoint", "check_onnx", "main"]

OPSET = 18


class ExportedTrajNet(nn.Module):
    """TrajNet with both outputs of the ONNX contract: ``(pose (1, 6), T_cur_prev (1, 4, 4))``."""

    def __init__(self, trajnet: TrajNet):
        super().__init__()
        self.trajnet = trajnet

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pose = self.trajnet(frames)
        return pose, pose_vec_to_mat(pose)


def _metadata(canonical: CanonicalCamera, exporter: str, training: dict[str, Any]) -> dict[str, str]:
    p = METADATA_PREFIX
    meta = {
        p + "model": "trajnet",
        p + "format_version": str(MODEL_FORMAT_VERSION),
        p + "input_order": "previous,current",
        p + "input_range": "0..255 gray, canonical camera",
        p + "normalization": f"(x / 255 - {IMAGE_MEAN}) / {IMAGE_STD}",
        p + "output": "pose = (rx, ry, rz, tx, ty, tz) of T_{t,t-1} (maps camera t-1 points into camera t; "
                      "axis-angle radians; translation up to scale); T_cur_prev = the same as a 4x4 matrix",
        p + "exporter": exporter,
        p + "training": json.dumps(training, default=str),
    }
    meta.update(canonical.metadata())
    return meta


def export_trajnet(
    trajnet: TrajNet,
    path: str | Path,
    canonical: CanonicalCamera,
    training: dict[str, Any] | None = None,
    check: bool = True,
    verbose: bool = False,
) -> dict[str, Any]:
    """Write ``trajnet`` as an ONNX file for :class:`ddso.priors.TrajNetPrior` (see the module
    docstring). Returns ``{"path", "exporter", "max_abs_diff"}`` (the torch/onnxruntime
    difference on random inputs, when ``check``)."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = ExportedTrajNet(trajnet).eval().float().cpu()
    example = (torch.rand(1, 2, canonical.height, canonical.width) * 255.0,)
    names = dict(input_names=["frames"], output_names=["pose", "T_cur_prev"])
    exporter = "dynamo"
    # The dynamo exporter logs a warning per missing optional op library (torchvision): noise here.
    onnx_logger = logging.getLogger("torch.onnx")
    level = onnx_logger.level
    onnx_logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(model, example, dynamo=True, opset_version=OPSET, external_data=False,
                                        verbose=verbose, **names)
        proto = program.model_proto
    except Exception as e:  # noqa: BLE001 - any dynamo failure falls back, and says so
        print(f"dynamo ONNX export failed ({type(e).__name__}: {e}); falling back to the TorchScript exporter",
              file=sys.stderr)
        exporter = "torchscript (dynamo export failed)"
        buf = io.BytesIO()
        torch.onnx.export(model, example, buf, dynamo=False, opset_version=OPSET, **names)
        proto = onnx.load_from_string(buf.getvalue())
    finally:
        onnx_logger.setLevel(level)
    meta = _metadata(canonical, exporter, training or {})
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name = "ddso training.export"
    onnx.checker.check_model(proto)
    onnx.save_model(proto, str(path), save_as_external_data=False)
    result: dict[str, Any] = {"path": str(path), "exporter": exporter, "bytes": path.stat().st_size}
    if check:
        result["max_abs_diff"] = check_onnx(trajnet, path, canonical)
    return result


def check_onnx(trajnet: TrajNet, path: str | Path, canonical: CanonicalCamera, trials: int = 3, seed: int = 0) -> float:
    """Largest absolute difference between torch and onnxruntime over both outputs on random
    0..255 inputs."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    model = ExportedTrajNet(trajnet).eval().float().cpu()
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(trials):
        x = (rng.random((1, 2, canonical.height, canonical.width)) * 255.0).astype(np.float32)
        with torch.no_grad():
            ref = [t.numpy() for t in model(torch.from_numpy(x))]
        got = session.run(["pose", "T_cur_prev"], {"frames": x})
        worst = max(worst, *(float(np.abs(a - b).max()) for a, b in zip(ref, got)))
    return worst


def export_checkpoint(checkpoint: str | Path, path: str | Path, check: bool = True) -> dict[str, Any]:
    """Export the TrajNet of a ``training.train`` checkpoint."""
    from .train import load_checkpoint

    state = load_checkpoint(checkpoint)
    canonical = CanonicalCamera(**state["canonical"])
    trajnet = TrajNet()
    trajnet.load_state_dict(state["trajnet"])
    cfg = state.get("config", {})
    training = {
        "checkpoint": Path(checkpoint).name,
        "iteration": state.get("iteration"),
        "sequences": state.get("training_sequences"),
        "loss_weights": {k: cfg.get(k) for k in ("alpha", "beta", "gamma", "delta")},
        "batch_size": cfg.get("batch_size"),
        "world_size": state.get("world_size"),
        "lr": cfg.get("lr"),
    }
    return export_trajnet(trajnet, path, canonical, training, check=check)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(prog="python -m training.export", description="Export a checkpoint's TrajNet to ONNX.")
    p.add_argument("checkpoint", help="a checkpoint of python -m training.train (e.g. runs/NAME/checkpoints/last.pt)")
    p.add_argument("output", help="the .onnx file to write (python/ddso/models/trajnet.onnx for the bundled model)")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime-vs-torch check")
    args = p.parse_args(argv)
    result = export_checkpoint(args.checkpoint, args.output, check=not args.no_check)
    line = f"wrote {result['path']} ({result['bytes'] / 1e6:.2f} MB, {result['exporter']} exporter)"
    if "max_abs_diff" in result:
        line += f"; torch vs onnxruntime max |diff| {result['max_abs_diff']:.2e}"
    print(line)
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
