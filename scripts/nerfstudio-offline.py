"""Runs nerfstudio's ns-train or ns-render on a machine that cannot download.

nerfacto builds torchmetrics' LPIPS when it starts, for nerfstudio's own
evaluation, and that fetches torchvision's AlexNet weights from
download.pytorch.org, which these machines cannot reach (PyPI ships no copy).
Where the weights are not in torch's hub cache, LPIPS is replaced by a module
that reports NaN: only nerfstudio's evaluation uses it, which
deploy/recon/nerfacto-cpu.toml turns off; training and rendering do not.

    python nerfstudio-offline.py train|render ARGS...   (scripts/check-nerfstudio)
"""

import pathlib
import sys

import torch


def main():
    weights = pathlib.Path(torch.hub.get_dir()) / "checkpoints" / "alexnet-owt-7be5be79.pth"
    if not weights.exists():
        import torchmetrics.image
        import torchmetrics.image.lpip

        class LpipsUnavailable(torch.nn.Module):
            """LPIPS without its AlexNet weights: NaN."""

            def __init__(self, *args, **kwargs):
                super().__init__()

            def forward(self, *args, **kwargs):
                return torch.tensor(float("nan"))

        torchmetrics.image.lpip.LearnedPerceptualImagePatchSimilarity = LpipsUnavailable
        torchmetrics.image.LearnedPerceptualImagePatchSimilarity = LpipsUnavailable
        print(f"nerfstudio-offline: no {weights}: nerfstudio's own LPIPS metric reports NaN", file=sys.stderr)

    tool = sys.argv.pop(1) if len(sys.argv) > 1 else ""
    sys.argv[0] = f"ns-{tool}"
    if tool == "train":
        from nerfstudio.scripts.train import entrypoint
    elif tool == "render":
        from nerfstudio.scripts.render import entrypoint
    else:
        sys.exit(f"nerfstudio-offline: want train or render, got {tool!r}")
    entrypoint()


# Guarded: nerfstudio's data manager starts worker processes with the spawn
# method, which imports this file again in each of them.
if __name__ == "__main__":
    main()
