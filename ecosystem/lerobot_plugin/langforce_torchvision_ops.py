"""torchvision from PyPI beside the CPU build of torch 2.13 (docs/lerobot.md, the install recipe).

PyPI's torchvision wheels are CUDA builds: beside a CPU torch their compiled ops (_C.so) do not
load, which torchvision tolerates, except that its _meta_registrations registers fake kernels for
torchvision::nms and torchvision::qnms without checking, and fails the import with "operator
torchvision::nms does not exist". LeRobot imports torchvision at start (datasets/transforms.py) and
uses only its Python transforms. This module, imported at interpreter start by a .pth file the
recipe writes, declares the two operators' schemas (no kernels) the first time anything imports
torchvision, so the import goes through; calling nms still fails, as it would without the ops.
NOTE: a workaround for a machine without PyTorch's CPU wheel index; with that index, its
torchvision CPU build should need none of this.
"""
import sys

SCHEMA = "(Tensor dets, Tensor scores, float iou_threshold) -> Tensor"  # torchvision's nms and qnms


class TorchvisionCpuOps:
    """A meta path finder that finds nothing: on the first import of torchvision it declares the
    ops, removes itself and lets the usual finders import the package."""

    @classmethod
    def find_spec(cls, name, path=None, target=None):
        if name == "torchvision":
            sys.meta_path.remove(cls)
            import torch.library
            for op in ("nms", "qnms"):
                torch.library.define(f"torchvision::{op}", SCHEMA)
        return None


if TorchvisionCpuOps not in sys.meta_path:
    sys.meta_path.insert(0, TorchvisionCpuOps)
