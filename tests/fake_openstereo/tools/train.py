import argparse
import logging
import os
import sys

import torch
import torch.distributed as dist

sys.path.insert(0, "./")
from cfgs.data_basic import DATA_PATH_DICT
from stereo.modeling import build_trainer
from stereo.utils import common_utils


def parse_config():
    parser = argparse.ArgumentParser()
    parser.add_argument("--dist_mode", action="store_true", default=False)
    parser.add_argument("--cfg_file", type=str, required=True)
    parser.add_argument("--fix_random_seed", action="store_true", default=False)
    parser.add_argument("--save_root_dir", type=str, default="./output")
    parser.add_argument("--extra_tag", type=str, default="default")
    parser.add_argument("--workers", type=int, default=0)
    args = parser.parse_args()
    cfgs = common_utils.to_attr(common_utils.config_loader(args.cfg_file))
    for each in cfgs.DATA_CONFIG.DATA_INFOS:
        each.DATA_PATH = DATA_PATH_DICT[each.DATASET]
    args.run_mode = "train"
    return args, cfgs


def main():
    args, cfgs = parse_config()
    if args.dist_mode:
        dist.init_process_group(backend="nccl")
        local_rank, global_rank = int(os.environ["LOCAL_RANK"]), int(os.environ["RANK"])
    else:
        local_rank = global_rank = 0
    torch.cuda.set_device(local_rank)
    if args.fix_random_seed:
        torch.manual_seed(global_rank)
    args.output_dir = os.path.join(args.save_root_dir, cfgs.MODEL.NAME, args.extra_tag)
    args.ckpt_dir = os.path.join(args.output_dir, "ckpt")
    os.makedirs(args.ckpt_dir, exist_ok=True)
    logger = common_utils.create_logger(rank=local_rank)
    logger.addHandler(logging.StreamHandler(sys.stdout))
    trainer = build_trainer(args, cfgs, local_rank, global_rank, logger, None)
    for epoch in range(trainer.last_epoch + 1, trainer.total_epochs):
        trainer.train(epoch)
        trainer.save_ckpt(epoch)
        trainer.evaluate(epoch)


if __name__ == "__main__":
    main()
