from .models.gwcnet.trainer import Trainer as GwcNetTrainer
from .models.igev.trainer import Trainer as IGEVTrainer
from .models.msnet.trainer import Trainer as MSNetTrainer
from .models.psmnet.trainer import Trainer as PSMNetTrainer

try:
    from .models.foundationstereo.trainer import Trainer as FoundationStereoTrainer
except ImportError as e:
    raise ValueError("FoundationStereo needs its optional dependencies") from e

try:
    from .models.fast_foundationstereo.trainer import (
        Trainer as FastFoundationStereoTrainer,
    )
except ImportError as e:
    raise ValueError("FastFoundationStereo needs its optional dependencies") from e

__all__ = {
    "PSMNet": PSMNetTrainer,
    "GwcNet": GwcNetTrainer,
    "MSNet2D": MSNetTrainer,
    "MSNet3D": MSNetTrainer,
    "IGEV": IGEVTrainer,
    "FoundationStereo": FoundationStereoTrainer,
    "FastFoundationStereo": FastFoundationStereoTrainer,
}


def build_trainer(args, cfgs, local_rank, global_rank, logger, tb_writer):
    return __all__[cfgs.MODEL.NAME](args, cfgs, local_rank, global_rank, logger, tb_writer)
