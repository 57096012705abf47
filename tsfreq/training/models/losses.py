"""The study's training losses, as pure functions of tensors.

Every loss takes the ground truth ``target`` [B, T, 2] and a boolean ``mask`` [B, T]
(the finite future steps); masked steps contribute nothing and a sample with no valid
step contributes nothing either, so a batch of partly unknown futures trains on what is
known instead of on zero-filled positions. Reductions are means over the batch so that
the loss scale does not depend on the batch size.

``head_loss`` dispatches on the keys of a trajectory head's output (see
:mod:`tsfreq.training.models.heads`), which is how one registered loss serves the three
E2EDriver heads.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F

LOG_2PI = math.log(2.0 * math.pi)


def _mask(target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return torch.ones(target.shape[:-1], dtype=target.dtype, device=target.device)
    return mask.to(target.dtype)


def mse_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error over the valid (sample, step, coordinate) entries.

    pred, target: [B, T, D]; mask: [B, T]. 0 when no step is valid.
    """
    m = _mask(target, mask)
    sq = ((pred - target) ** 2).sum(-1) * m
    return sq.sum() / (m.sum() * target.shape[-1]).clamp_min(1.0)


def gmm_nll(means: torch.Tensor, sigmas: torch.Tensor, logits: torch.Tensor, target: torch.Tensor,
            mask: torch.Tensor | None = None) -> torch.Tensor:
    """Negative log-likelihood of a mixture of K diagonal Gaussian trajectories, mean over the batch.

    ``-logsumexp_k(log pi_k + sum_t sum_d log N(y_td | mu_ktd, sigma_ktd))`` with
    ``pi = softmax(logits)``; the sum over t runs over the valid steps only. means,
    sigmas: [B, K, T, D] (sigmas > 0); logits: [B, K]; target: [B, T, D]; mask: [B, T].
    This is the true mixture likelihood (the log-sum-exp is over the components of the
    whole trajectory), not a per-step or winner-only surrogate.
    """
    m = _mask(target, mask)[:, None, :, None]  # [B, 1, T, 1]
    z = (target[:, None] - means) / sigmas
    log_n = -0.5 * z**2 - torch.log(sigmas) - 0.5 * LOG_2PI  # [B, K, T, D]
    log_lik = (log_n * m).sum(dim=(-1, -2))  # [B, K]
    log_pi = torch.log_softmax(logits, dim=-1)
    return -torch.logsumexp(log_pi + log_lik, dim=-1).mean()


def winner_index(modes: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Index [B] of the mode nearest the target (sum of squared distances over valid steps)."""
    m = _mask(target, mask)[:, None, :]
    dist = (((modes - target[:, None]) ** 2).sum(-1) * m).sum(-1)  # [B, M]
    return dist.argmin(dim=-1)


def wta_loss(modes: torch.Tensor, logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
             class_weight: float = 1.0) -> torch.Tensor:
    """Winner-takes-all regression plus mode classification.

    The winner is the mode with the smallest squared error to the target; the loss is the
    winner's MSE (as :func:`mse_loss`) plus ``class_weight`` times ``-log p(winner)``,
    ``p = softmax(logits)``, mean over the batch. Only the winner is regressed, so modes
    specialise instead of collapsing onto the mean. modes: [B, M, T, D]; logits: [B, M].
    """
    winner = winner_index(modes, target, mask)
    best = modes[torch.arange(modes.shape[0], device=modes.device), winner]  # [B, T, D]
    regression = mse_loss(best, target, mask)
    classification = F.cross_entropy(logits, winner)
    return regression + class_weight * classification


def command_l1_loss(per_command: torch.Tensor, command: torch.Tensor, target: torch.Tensor,
                    mask: torch.Tensor | None = None) -> torch.Tensor:
    """Tiny-SSR's imitation loss: L1 on the trajectory of the sample's command only.

    per_command: [B, C, T, D], one trajectory per command; command: [B, C] one-hot (a
    soft vector weights the commands' errors); mean absolute error over the valid
    (sample, step, coordinate) entries of the selected trajectory.
    """
    m = _mask(target, mask)  # [B, T]
    err = (per_command - target[:, None]).abs().sum(-1)  # [B, C, T]
    selected = (err * command.to(err.dtype)[:, :, None]).sum(1)  # [B, T]
    return (selected * m).sum() / (m.sum() * target.shape[-1]).clamp_min(1.0)


def bev_reconstruction_loss(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MSE between the world model's predicted next-step BEV features and the actual ones.

    The target is detached here as well: gradients flow only into the prediction, so
    the encoder cannot lower the loss by collapsing the target features.
    """
    return F.mse_loss(predicted, target.detach())


def head_loss(batch: dict[str, Any], output: dict[str, Any], class_weight: float = 1.0) -> torch.Tensor:
    """The loss of whichever trajectory head produced ``output``.

    ``gmm_modes`` present (the ``combined`` head): the study's combined objective
    ``l_mse * MSE(trajectory) + l_gmm * GMM-NLL + l_mnll * (winner-takes-all + mode
    classification)`` with ``(l_mse, l_gmm, l_mnll) = output["loss_weights"]``;
    ``sigmas`` present: Gaussian mixture NLL; ``modes`` present: winner-takes-all with
    mode classification; otherwise MSE on ``trajectory``. The combined objective puts its
    three weighted terms into ``output["loss_terms"]`` (the training logs show each).
    """
    target, mask = batch["future"], batch.get("future_mask")
    if "gmm_modes" in output:
        w_mse, w_gmm, w_mnll = output.get("loss_weights", (1.0, 1.0, 1.0))
        terms = {"mse": w_mse * mse_loss(output["trajectory"], target, mask),
                 "gmm": w_gmm * gmm_nll(output["gmm_modes"], output["gmm_sigmas"], output["gmm_logits"], target, mask),
                 "mnll": w_mnll * wta_loss(output["modes"], output["mode_logits"], target, mask, class_weight)}
        output["loss_terms"] = terms  # the weighted terms, for the training logs
        return terms["mse"] + terms["gmm"] + terms["mnll"]
    if "sigmas" in output:
        return gmm_nll(output["modes"], output["sigmas"], output["mode_logits"], target, mask)
    if "modes" in output:
        return wta_loss(output["modes"], output["mode_logits"], target, mask, class_weight)
    return mse_loss(output["trajectory"], target, mask)


def tiny_ssr_loss(batch: dict[str, Any], output: dict[str, Any], recon_weight: float = 1.0) -> torch.Tensor:
    """Command-masked L1 imitation plus ``recon_weight`` x next-step BEV reconstruction MSE."""
    loss = command_l1_loss(output["per_command"], batch["command"], batch["future"], batch.get("future_mask"))
    if "bev_predicted" in output and "bev_target" in output:
        recon = recon_weight * bev_reconstruction_loss(output["bev_predicted"], output["bev_target"])
        output["loss_terms"] = {"imitation": loss, "recon": recon}  # for the training logs
        loss = loss + recon
    return loss
