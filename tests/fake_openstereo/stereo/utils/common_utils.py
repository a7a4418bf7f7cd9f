import logging

import torch
import yaml


class AttrDict(dict):
    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError as e:
            raise AttributeError(name) from e

    def __setattr__(self, name, value):
        self[name] = value


def to_attr(value):
    if isinstance(value, dict):
        return AttrDict({k: to_attr(v) for k, v in value.items()})
    if isinstance(value, list):
        return [to_attr(v) for v in value]
    return value


def config_loader(path):
    with open(path) as f:
        return yaml.load(f, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))


def create_logger(rank=0):
    logger = logging.getLogger(f"fake_openstereo.{rank}")
    logger.setLevel(logging.INFO if rank == 0 else logging.ERROR)
    return logger


def save_checkpoint(model, is_dist, epoch, filename):
    state = model.module.state_dict() if is_dist else model.state_dict()
    torch.save({"epoch": epoch, "model_state": state}, filename)
