import os

import torch.utils.data as torch_data

from .dataset_utils import stereo_trans


def build_transform_by_cfg(transform_config):
    return stereo_trans.Compose([getattr(stereo_trans, c.NAME)(config=c) for c in transform_config])


class DatasetTemplate(torch_data.Dataset):
    def __init__(self, data_info, data_cfg, mode):
        super().__init__()
        self.data_info, self.data_cfg, self.mode = data_info, data_cfg, mode
        self.root = self.data_info.DATA_PATH
        self.split_file = self.data_info.DATA_SPLIT[mode.upper()]
        self.transform = build_transform_by_cfg(self.data_cfg.DATA_TRANSFORM[mode.upper()])
        with open(os.path.join(self.split_file)) as fp:
            self.data_list = [x.strip().split(" ") for x in fp.readlines() if x.strip()]

    def __len__(self):
        return len(self.data_list)


def custom_collate(data_list, concat_dataset):
    return torch_data.default_collate(data_list)
