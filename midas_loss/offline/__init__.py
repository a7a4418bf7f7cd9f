"""Offline jobs: target generation (:mod:`.generate`) and cross-domain evaluation
(:mod:`.evaluate`), and what they share.
"""
