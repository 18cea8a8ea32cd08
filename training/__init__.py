"""Training (torch): the policy and discriminator, the differentiable closed-loop rollout, the losses.

* ``training.gmm``: the K = 8 Gaussian mixture over AV-frame delta actions, reparameterised sampling with
  straight-through Gumbel-softmax from explicit noise;
* ``training.model``: group encoders, latent cross-attention (naive and efficient forms), GRU, GMM head,
  ``Policy.rollout`` with delta dynamics, ``Discriminator``;
* ``training.losses``: L_BC, L_D, L_P and their combination with per-model gradient routing;
* ``training.batch``: ``core`` segments -> tensors (``segment_example``, ``collate``).

Nothing outside ``training/`` (and ``export/``) imports torch: ``core`` and ``service`` stay torch-free.
"""
