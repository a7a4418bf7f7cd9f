import re

import numpy as np


def readpfm(path):
    with open(path, "rb") as f:
        color = f.readline().rstrip() == b"PF"
        width, height = map(int, re.findall(rb"\d+", f.readline()))
        scale = float(f.readline().rstrip())
        data = np.fromfile(f, "<f" if scale < 0 else ">f")
    shape = (height, width, 3) if color else (height, width)
    return np.flipud(data.reshape(shape)), abs(scale)
