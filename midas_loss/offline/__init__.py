"""Offline jobs: target generation (:mod:`.generate`) and cross-domain evaluation
(:mod:`.evaluate`, results in :mod:`.report`), and what they share: ensemble and model specs
(:mod:`.ensemble`) and running a model on a padded pair (:mod:`.inference`). Generation also
uses :mod:`.samples` (reading the pairs), :mod:`.resume` (the existing cache), :mod:`.dist`
(torchrun sharding), :mod:`.summary` (its report), :mod:`.stages` (the per-image stages) and
:mod:`.pipeline` (target construction in CPU workers, overlapped with the members); targets built
from the label alone (ADL's) go through :mod:`._labels` (no ensemble, no image).
"""
