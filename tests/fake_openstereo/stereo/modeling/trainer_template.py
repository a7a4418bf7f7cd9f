import os

import torch
import torch.distributed as dist
import torch.nn as nn

from stereo.datasets import build_dataloader
from stereo.utils import common_utils


class TrainerTemplate:
    def __init__(self, args, cfgs, local_rank, global_rank, logger, tb_writer, model):
        self.args, self.cfgs = args, cfgs
        self.local_rank, self.global_rank = local_rank, global_rank
        self.logger = logger
        self.model = self.build_model(model)
        self.eval_set, self.eval_loader, self.eval_sampler = build_dataloader(
            cfgs.DATA_CONFIG, cfgs.EVALUATOR.BATCH_SIZE_PER_GPU, args.dist_mode, args.workers, "evaluating")
        if args.run_mode == "train":
            self.train_set, self.train_loader, self.train_sampler = build_dataloader(
                cfgs.DATA_CONFIG, cfgs.OPTIMIZATION.BATCH_SIZE_PER_GPU, args.dist_mode, args.workers, "training")
            self.total_epochs = cfgs.OPTIMIZATION.NUM_EPOCHS
            self.max_iter = cfgs.OPTIMIZATION.get("MAX_ITER", self.total_epochs * len(self.train_loader))
            self.last_epoch = -1
            params = [p for p in self.model.parameters() if p.requires_grad]
            self.optimizer = torch.optim.SGD(params, lr=cfgs.OPTIMIZATION.OPTIMIZER.LR)
            self.amp_dtype = getattr(torch, cfgs.OPTIMIZATION.get("AMP_DTYPE", "float16"))

    def build_model(self, model):
        if self.cfgs.OPTIMIZATION.SYNC_BN and self.args.dist_mode:
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        model = model.to(self.local_rank)
        if self.args.dist_mode:
            model = nn.parallel.DistributedDataParallel(
                model, device_ids=[self.local_rank], output_device=self.local_rank,
                find_unused_parameters=self.cfgs.MODEL.FIND_UNUSED_PARAMETERS)
        return model

    def _device_type(self):
        return torch.device(self.local_rank).type if not isinstance(self.local_rank, int) else "cuda"

    def train(self, current_epoch, tbar=None):
        self.model.train()
        if self.args.dist_mode:
            self.train_sampler.set_epoch(current_epoch)
        self.train_one_epoch(current_epoch, tbar)
        if self.args.dist_mode:
            dist.barrier()

    def train_one_epoch(self, current_epoch, tbar=None):
        loss_func = self.model.module.get_loss if self.args.dist_mode else self.model.get_loss
        for i, data in enumerate(self.train_loader):
            if current_epoch * len(self.train_loader) + i >= self.max_iter:
                break
            self.optimizer.zero_grad()
            for k, v in data.items():
                data[k] = v.to(self.local_rank) if torch.is_tensor(v) else v
            with torch.autocast(self._device_type(), dtype=self.amp_dtype, enabled=self.cfgs.OPTIMIZATION.AMP):
                # DDP hands the module a copy of its inputs; do the same without DDP
                model_pred = self.model(data if self.args.dist_mode else dict(data))
                loss, _tb_info = loss_func(model_pred, data)
            loss.backward()
            self.optimizer.step()
            self.logger.info("Training Epoch:%d Iter:%d Loss:%.6g", current_epoch, i, loss.item())

    @torch.no_grad()
    def evaluate(self, current_epoch):
        self.model.eval()
        epes = []
        for data in self.eval_loader:
            for k, v in data.items():
                data[k] = v.to(self.local_rank) if torch.is_tensor(v) else v
            disp_pred = self.model(dict(data))["disp_pred"].squeeze(1)
            mask = (data["disp"] < self.cfgs.EVALUATOR.MAX_DISP) & (data["disp"] > 0)
            epes.append((disp_pred - data["disp"]).abs()[mask].mean())
        self.logger.info("Epoch %d metrics: epe %.6g", current_epoch, float(torch.stack(epes).mean()))
        if self.args.dist_mode:
            dist.barrier()

    def save_ckpt(self, current_epoch):
        if self.global_rank == 0:
            path = os.path.join(self.args.ckpt_dir, f"checkpoint_epoch_{current_epoch}.pth")
            common_utils.save_checkpoint(self.model, self.args.dist_mode, current_epoch, path)
        if self.args.dist_mode:
            dist.barrier()
