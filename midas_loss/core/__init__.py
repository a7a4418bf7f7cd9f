"""Rules every layer shares (internal API): validation, the empty slot, dtypes, valid pixels.

Nothing here is user API; the names are public so that the other subpackages can import them.
"""
