from stereo.modeling.trainer_template import TrainerTemplate

from .MSNet2D import MSNet2D
from .MSNet3D import MSNet3D

__all__ = {"MSNet2D": MSNet2D, "MSNet3D": MSNet3D}


class Trainer(TrainerTemplate):
    def __init__(self, args, cfgs, local_rank, global_rank, logger, tb_writer):
        model = __all__[cfgs.MODEL.NAME](cfgs.MODEL)
        super().__init__(args, cfgs, local_rank, global_rank, logger, tb_writer, model)
