"""The training losses (pipeline/rock_model.py's heads): CenterNet focal loss on the centre heatmap, BCE + Dice on the
foreground, L1 on the offsets, and the dynamic mask head's BCE + Dice at each rock's cells."""

from __future__ import annotations

MASK_INTERIOR_SAMPLES = 8  # TrainParams.mask_interior_samples default, and the validation loss's (`_mask_head_losses`)


def losses(output, targets: dict, controller=None, interior_samples: int = MASK_INTERIOR_SAMPLES) -> dict:
    """The network's losses: CenterNet focal loss on the heatmap, BCE + soft Dice on the foreground, L1 on the
    offsets of the rock cells, and with the mask head (its `controller` then needed) BCE + Dice on the masks its
    dynamic head draws (`_mask_head_losses`; torch tensors in, a dict of scalar tensors out, "total" their weighted
    sum)."""
    import torch
    import torch.nn.functional as F

    heat = torch.sigmoid(output[:, 0]).clamp(1e-4, 1 - 1e-4)
    gt = targets["heat"]
    pos = gt >= 1.0
    focal_pos = -(((1 - heat) ** 2) * torch.log(heat))[pos].sum()
    focal_neg = -(((1 - gt) ** 4) * heat**2 * torch.log(1 - heat))[~pos].sum()
    focal = (focal_pos + focal_neg) / pos.sum().clamp(min=1)
    fg_logit, fg = output[:, 1], targets["fg"]
    bce = F.binary_cross_entropy_with_logits(fg_logit, fg)
    p = torch.sigmoid(fg_logit)
    dice = 1 - (2 * (p * fg).sum() + 1) / (p.sum() + fg.sum() + 1)
    w = targets["offset_weight"]
    l1 = ((output[:, 2:4] - targets["offset"]).abs().sum(1) * w).sum() / w.sum().clamp(min=1)
    parts = {"heat": focal, "fg_bce": bce, "fg_dice": dice, "offset": l1}
    total = focal + bce + dice + 2.0 * l1
    if controller is not None:
        parts |= _mask_head_losses(output, targets, controller, interior_samples)
        total = total + parts["mask_bce"] + parts["mask_dice"]
    return {"total": total} | parts


def _mask_head_losses(output, targets: dict, controller, interior_samples: int) -> dict:
    """BCE and Dice (averaged over the positions) of the masks the dynamic head draws, against the cells of
    `cell_instance` that are the position's instance. The positions: each cell of `mask_centre` (where a rock's peak
    should be) and about `interior_samples` random other cells of each of those rocks, so that a spurious second
    peak on a rock draws the whole rock too (and mask NMS drops it as a duplicate) instead of a fragment."""
    import torch
    import torch.nn.functional as F

    from pipeline.rock_model import MASK_FEATURES, dynamic_mask_logits, peak_params

    centre, cell_instance = targets["mask_centre"], targets["cell_instance"]
    b, r, c = torch.nonzero(centre > 0, as_tuple=True)
    if len(b) == 0:
        zero = output.sum() * 0.0
        return {"mask_bce": zero, "mask_dice": zero}
    centre_ids = centre[b, r, c].long()
    n_ids = int(cell_instance.max()) + 1
    device = output.device
    is_target = torch.zeros((len(centre), n_ids), dtype=torch.bool, device=device)
    is_target[b, centre_ids] = True
    bi, ri, ci = torch.nonzero((cell_instance > 0) & (centre == 0), as_tuple=True)
    ids = cell_instance[bi, ri, ci].long()
    counts = torch.zeros((len(centre), n_ids), device=device)
    counts.index_put_((bi, ids), torch.ones(len(bi), device=device), accumulate=True)
    drawn = is_target[bi, ids] & (torch.rand(len(bi), device=device) < interior_samples / counts[bi, ids])
    b, r, c = torch.cat([b, bi[drawn]]), torch.cat([r, ri[drawn]]), torch.cat([c, ci[drawn]])
    ids = torch.cat([centre_ids, ids[drawn]])
    features = output[b, 4 : 4 + MASK_FEATURES]
    logits = dynamic_mask_logits(features, peak_params(output, controller, b, r, c), torch.stack([r, c], 1))
    truth = (cell_instance[b] == ids[:, None, None]).float()
    bce = F.binary_cross_entropy_with_logits(logits, truth)
    prob = torch.sigmoid(logits).flatten(1)
    truth = truth.flatten(1)
    dice = 1 - (2 * (prob * truth).sum(1) + 1) / (prob.sum(1) + truth.sum(1) + 1)
    return {"mask_bce": bce, "mask_dice": dice.mean()}
