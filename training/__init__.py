"""TrajNet training: unsupervised monocular pose (TrajNet) and depth (DepthNet) in PyTorch.

Follows the seed paper's section III-A and IV-A (losses eq. 1-11). Modules, one concept each:

- :mod:`training.geometry`: axis-angle ↔ matrix, SE(3) helpers, back-projection, projection,
  inverse warping with bilinear ``grid_sample``;
- :mod:`training.ssim`: per-pixel SSIM;
- :mod:`training.models`: :class:`~training.models.TrajNet` and :class:`~training.models.DepthNet`;
- :mod:`training.losses`: ``L_c``, ``L_smooth``, ``L_da``, ``L_p2t`` and eq. 1;
- :mod:`training.objective`: one step's forward pass over a 3-frame snippet;
- :mod:`training.canonical`: the torch twin of the canonical-camera warp of :mod:`ddso.priors`;
- :mod:`training.data`: snippets from KITTI-layout folders / synthetic sequences, augmentation;
- :mod:`training.validation`: TrajNet's integrated trajectory on held-out sequences;
- :mod:`training.train`: ``python -m training.train`` (CPU, one GPU, ``torchrun``);
- :mod:`training.export`: ``python -m training.export CHECKPOINT OUT.onnx``;
- :mod:`training.make_dataset`: renders the synthetic training set for the shipped model.

Needs the ``train`` extra (``pip install -e ".[train]"``: torch, onnx, onnxscript); inference
(:class:`ddso.priors.TrajNetPrior`) needs only onnxruntime.
"""
