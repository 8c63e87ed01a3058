"""Self-supervised pretraining of the Point-BERT-style encoder: masked point-group
reconstruction (Point-MAE) on our own scene clouds — the "pretrained weights" ablation.

    python -m n2m_drake.n2m.pretrain --data outputs/n2m_rollouts/pick [more dirs...] \\
        --output_dir outputs/n2m_pretrain [--max_minutes 10] [--mask_ratio 0.6]
    python -m n2m_drake.n2m.train ... --pretrained outputs/n2m_pretrain/<run>/encoder.pt

Each cloud (an augmented, re-rendered view of a rollout's scene, exactly what N2M trains on)
is grouped as the encoder groups it (FPS centres + kNN). A random ``mask_ratio`` of the groups
is hidden; the encoder's tokenizer + transformer see only the visible tokens (with their
centres' positional embedding); a light decoder (transformer over the visible codes + one
learned mask token per hidden group, all with positional embeddings) predicts each hidden
group's neighbour offsets from its centre, scored by the symmetric Chamfer distance (L2²).
The encoder runs on the visible quarter-to-half of the tokens, so a masked step costs less
than a supervised one. Only the encoder's weights are kept (``encoder.pt``); the CLS token
is not trained here (it is learned in the supervised stage).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import io
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import ConcatDataset

from n2m_drake.cli import check_output_dir, nonneg_int, positive_int, run_main
from n2m_drake.n2m.batches import collate
from n2m_drake.n2m.data.augment import AugmentConfig
from n2m_drake.n2m.data.dataset import OUTCOMES, N2MDataset
from n2m_drake.n2m.data.loader import make_dataloader, one_thread_beside_workers
from n2m_drake.n2m.data.rollouts import read_manifest
from n2m_drake.n2m.encoders import (
    PointBertConfig,
    PointBertEncoder,
    TransformerBlock,
    encoder_config_from_dict,
    encoder_config_to_dict,
    gather_points,
)
from n2m_drake.n2m.fitting import TrainConfig as OptimConfig
from n2m_drake.n2m.fitting import lr_factor, make_optimizer
from n2m_drake.n2m.grouping import CloudGroups
from n2m_drake.n2m.model import CheckpointError, CheckpointNotFoundError
from n2m_drake.runs import make_run_dir, write_atomic, write_json

FORMAT = "n2m_drake.n2m.pretrained_encoder"
VERSION = 1
ENCODER_FILE = "encoder.pt"


@dataclasses.dataclass(frozen=True)
class MaeConfig:
    """Masked-autoencoder settings.

    Attributes:
        mask_ratio: fraction of groups hidden from the encoder.
        decoder_depth, decoder_heads: the light reconstruction transformer (width = encoder's).
    """

    mask_ratio: float = 0.6
    decoder_depth: int = 2
    decoder_heads: int = 4

    def __post_init__(self) -> None:
        if not 0.0 < self.mask_ratio < 1.0:
            raise ValueError(f"mask_ratio must be in (0, 1), got {self.mask_ratio}")


def chamfer_l2(pred: Tensor, target: Tensor) -> Tensor:
    """Symmetric Chamfer distance (mean squared L2) between point sets (..., n, 3), (..., m, 3)."""
    d = torch.cdist(pred.float(), target.float()) ** 2
    return d.min(dim=-1).values.mean() + d.min(dim=-2).values.mean()


class PointMAE(nn.Module):
    """A `PointBertEncoder` plus the masked-reconstruction decoder."""

    def __init__(self, encoder_cfg: PointBertConfig, config: MaeConfig | None = None) -> None:
        super().__init__()
        config = config or MaeConfig()
        if not isinstance(encoder_cfg, PointBertConfig):
            raise ValueError("Point-MAE pretraining needs the point_bert encoder")
        self.config = config
        self.encoder = PointBertEncoder(encoder_cfg)
        dim = encoder_cfg.dim
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.decoder_pos = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, dim))
        self.decoder = nn.ModuleList(
            TransformerBlock(dim, config.decoder_heads, 4.0, 0.0)
            for _ in range(config.decoder_depth)
        )
        self.decoder_norm = nn.LayerNorm(dim)
        self.predict = nn.Linear(dim, 3 * encoder_cfg.group_size)
        nn.init.normal_(self.mask_token, std=0.02)

    def forward(self, points: Tensor, groups: CloudGroups, generator: torch.Generator) -> Tensor:
        """The reconstruction loss of one batch (a fresh random mask per cloud)."""
        enc = self.encoder
        cfg = enc.config
        tokens, centers = enc.tokenize(points, groups)  # (B, G, D), (B, G, 3)
        b, g, d = tokens.shape
        num_masked = max(1, min(g - 1, int(round(self.config.mask_ratio * g))))
        order = torch.argsort(torch.rand(b, g, generator=generator), dim=1)
        hidden, visible = order[:, :num_masked], order[:, num_masked:]

        def take(x: Tensor, idx: Tensor) -> Tensor:
            return torch.gather(x, 1, idx.unsqueeze(-1).expand(-1, -1, x.shape[-1]))

        x = take(tokens, visible)
        pos = enc.pos_embed(take(centers, visible))
        for block in enc.blocks:
            x = block(x + pos)
        x = enc.norm(x)
        y = torch.cat([x, self.mask_token.expand(b, num_masked, -1)], dim=1)
        all_centers = torch.cat([take(centers, visible), take(centers, hidden)], dim=1)
        dpos = self.decoder_pos(all_centers)
        for block in self.decoder:
            y = block(y + dpos)
        y = self.decoder_norm(y[:, -num_masked:])
        pred = self.predict(y).reshape(b, num_masked, cfg.group_size, 3)
        nbr_idx = torch.gather(
            groups.neighbors[0], 1, hidden.unsqueeze(-1).expand(-1, -1, cfg.group_size)
        )
        nbrs = gather_points(points[..., :3], nbr_idx)
        target = (nbrs - take(centers, hidden).unsqueeze(2)) / cfg.local_scale_m
        return chamfer_l2(pred.float().flatten(0, 1), target.float().flatten(0, 1))


def save_pretrained(path: Path, encoder: PointBertEncoder, extra: dict | None = None) -> None:
    """Atomically write the encoder's weights and config."""
    buffer = io.BytesIO()
    torch.save(
        {
            "format": FORMAT,
            "version": VERSION,
            "encoder_config": encoder_config_to_dict(encoder.config),
            "state_dict": {k: v.detach().cpu() for k, v in encoder.state_dict().items()},
            "extra": dict(extra or {}),
        },
        buffer,
    )
    write_atomic(path, buffer.getvalue())


def load_pretrained(path: str | Path) -> tuple[dict[str, Tensor], PointBertConfig]:
    """(state_dict, encoder config) of a file written by `save_pretrained`; clear errors
    for a missing, corrupt or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointNotFoundError(f"no pretrained encoder at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch's several-line text stays in the cause
        raise CheckpointError(
            f"{path} is not a readable pretrained-encoder file (corrupt or truncated?)"
        ) from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a pretrained-encoder file (format tag missing)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path} has version {payload.get('version')}, expected {VERSION}")
    return payload["state_dict"], encoder_config_from_dict(payload["encoder_config"])


def pretrain(
    data: list[str],
    run_dir: Path,
    *,
    encoder_cfg: PointBertConfig | None = None,
    mae: MaeConfig | None = None,
    optim: OptimConfig | None = None,
    augment: AugmentConfig | None = None,
    epochs: int = 20,
    batch_size: int = 32,
    max_minutes: float | None = 10.0,
    max_items_per_epoch: int | None = None,
    num_workers: int = 1,
    seed: int = 0,
    progress: bool = True,
    outcome: str = "failure",
) -> dict[str, Any]:
    """Pretrain on the rollouts of the `data` directories whose outcome is `outcome`
    (`N2MDataset`: "success", "failure" or "any"); an epoch is `max_items_per_epoch` random
    items (None: all of them); writes
    ``run_dir/encoder.pt`` (after every epoch) and ``metrics.json``; returns the metrics."""
    from tqdm import tqdm

    encoder_cfg = encoder_cfg or PointBertConfig()
    mae = mae or MaeConfig()
    optim = optim or OptimConfig(lr=1e-3, warmup_steps=20)
    augment = augment or AugmentConfig()
    torch.manual_seed(seed)
    datasets = [
        N2MDataset(d, split="all", config=augment, lenient=True, outcome=outcome) for d in data
    ]
    dataset = ConcatDataset(datasets)
    if len(dataset) == 0:
        raise ValueError(f"no items in {data}")
    model = PointMAE(encoder_cfg, mae)
    model.train()
    optimizer = make_optimizer(model, optim)
    items = len(dataset) if max_items_per_epoch is None else min(len(dataset), max_items_per_epoch)
    steps_per_epoch = max(1, items // batch_size)
    levels = model.encoder.grouping_levels()
    generator = torch.Generator().manual_seed(seed)
    history, step, spent = [], 0, 0.0
    planned = epochs
    budget_s = max_minutes * 60 if max_minutes else None
    with one_thread_beside_workers(num_workers):
        for epoch in range(epochs):
            if epoch >= planned:
                break
            t0 = time.perf_counter()
            for ds in datasets:
                ds.set_epoch(epoch)
            loader = make_dataloader(
                dataset,  # type: ignore[arg-type]
                batch_size=batch_size,
                shuffle=True,
                num_workers=num_workers,
                seed=seed * 1_000_003 + epoch,
                drop_last=len(dataset) >= batch_size,
                collate_fn=functools.partial(collate, levels=levels),
            )
            losses = []
            batches = loader if not progress else tqdm(loader, total=steps_per_epoch, leave=False)
            for i, collated in enumerate(batches):
                if i >= steps_per_epoch:
                    break
                factor = lr_factor(step, step / (planned * steps_per_epoch), optim)
                for group in optimizer.param_groups:
                    group["lr"] = optim.lr * factor
                groups = collated["groups"].to_torch()
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=optim.bf16_autocast):
                    loss = model(collated["points"], groups, generator)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), optim.grad_clip_norm or math.inf)
                if torch.isfinite(loss):
                    optimizer.step()
                losses.append(float(loss.detach()))
                step += 1
            epoch_s = time.perf_counter() - t0
            spent += epoch_s
            history.append({"epoch": epoch, "chamfer": float(np.mean(losses)), "epoch_s": epoch_s})
            if epoch == 0 and budget_s is not None:
                planned = min(planned, max(1, int(budget_s // max(epoch_s, 1e-6))))
            metrics = {
                "history": history,
                "planned_epochs": planned,
                "train_seconds": spent,
                "items": len(dataset),
                "items_per_epoch": items,
                "rollouts": sum(len(ds.rollouts) for ds in datasets),
                "data": list(data),
                "outcome": outcome,
                "mae": dataclasses.asdict(mae),
            }
            save_pretrained(run_dir / ENCODER_FILE, model.encoder, {"epoch": epoch})
            write_json(run_dir / "metrics.json", metrics)
            print(f"pretrain epoch {epoch}: chamfer {history[-1]['chamfer']:.4f} ({epoch_s:.0f} s)")
            if budget_s is not None and spent >= budget_s:
                break
    return metrics


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.n2m.pretrain", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--data", nargs="+", required=True, help="rollout directories")
    parser.add_argument("--output_dir", default="outputs/n2m_pretrain")
    parser.add_argument("--epochs", type=positive_int, default=20)
    parser.add_argument("--max_minutes", type=float, default=10.0)
    parser.add_argument("--batch_size", type=positive_int, default=32)
    parser.add_argument("--mask_ratio", type=float, default=MaeConfig.mask_ratio)
    parser.add_argument("--num_viewpoints", type=positive_int, default=AugmentConfig.num_viewpoints)
    parser.add_argument("--num_workers", type=nonneg_int, default=1)
    parser.add_argument(
        "--outcome",
        choices=OUTCOMES,
        default="failure",
        help="which rollouts' scenes to learn from: failures are unlabelled scenes for free, "
        "and keep the supervised rollouts' (held-out ones included) out of pretraining",
    )
    parser.add_argument(
        "--items_per_epoch", type=positive_int, help="random items per epoch (default: all)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--debug", action="store_true", help="tiny run, finishes in seconds")
    parser.add_argument("--no_progress", action="store_true")
    args = parser.parse_args(argv)
    check_output_dir(args.output_dir)
    for data in args.data:
        read_manifest(data)  # a missing or corrupt rollout directory, before any work
    run_dir = make_run_dir(args.output_dir, "mae", "point_bert", args.seed)
    pretrain(
        args.data,
        run_dir,
        mae=MaeConfig(mask_ratio=args.mask_ratio),
        augment=AugmentConfig(num_viewpoints=12 if args.debug else args.num_viewpoints),
        epochs=1 if args.debug else args.epochs,
        batch_size=4 if args.debug else args.batch_size,
        max_minutes=args.max_minutes if args.max_minutes > 0 else None,
        max_items_per_epoch=8 if args.debug else args.items_per_epoch,
        outcome=args.outcome,
        num_workers=0 if args.debug else args.num_workers,
        seed=args.seed,
        progress=not args.no_progress,
    )
    print(f"n2m.pretrain: encoder -> {run_dir / ENCODER_FILE}")
    return run_dir


if __name__ == "__main__":
    raise SystemExit(run_main(main))
