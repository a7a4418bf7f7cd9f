"""The authors' release (``preset="official"``): its mode split, chain clustering, label
correction and valid-pixel rule. The only place ``preset="official"`` dispatches to.
"""
