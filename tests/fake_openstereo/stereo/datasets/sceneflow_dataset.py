import os

import numpy as np
from PIL import Image

from .dataset_template import DatasetTemplate
from .dataset_utils.readpfm import readpfm


class SceneFlowDataset(DatasetTemplate):
    def __getitem__(self, idx):
        item = self.data_list[idx]
        left_path, right_path, disp_path = [os.path.join(self.root, x) for x in item[0:3]]
        sample = {
            "left": np.array(Image.open(left_path).convert("RGB"), dtype=np.float32),
            "right": np.array(Image.open(right_path).convert("RGB"), dtype=np.float32),
            "disp": readpfm(disp_path)[0].astype(np.float32),
        }
        sample = self.transform(sample)
        sample["valid"] = sample["disp"] < 512
        sample["index"] = idx
        sample["name"] = left_path
        return sample
