from functools import partial

import torch
from torch.utils.data import DataLoader, RandomSampler, SequentialSampler
from torch.utils.data.distributed import DistributedSampler

from .dataset_template import custom_collate
from .sceneflow_dataset import SceneFlowDataset


class KittiDataset(SceneFlowDataset):
    """Stands for upstream's other data sets: another class, read the same way here."""


__all__ = {"SceneFlowDataset": SceneFlowDataset, "KittiDataset": KittiDataset}


def build_dataloader(data_cfg, batch_size, is_dist, workers, mode):
    dataset = torch.utils.data.ConcatDataset(
        [__all__[info.DATASET](data_info=info, data_cfg=data_cfg, mode=mode) for info in data_cfg.DATA_INFOS])
    shuffle = mode == "training"
    if is_dist:
        sampler = DistributedSampler(dataset, shuffle=shuffle)
    else:
        sampler = RandomSampler(dataset) if shuffle else SequentialSampler(dataset)
    loader = DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers,
                        collate_fn=partial(custom_collate, concat_dataset=dataset), drop_last=False)
    return dataset, loader, sampler
