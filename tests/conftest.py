import os
import sys

from hypothesis import settings

# tests/_reference.py is imported by name from the tests.
sys.path.insert(0, os.path.dirname(__file__))

# The default profile is derandomized, so a CI run is reproducible: the same examples every run.
# `HYPOTHESIS_PROFILE=explore python -m pytest` draws fresh random examples (and more of them)
# to hunt for new counterexamples.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", max_examples=200, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
