"""Test policy, for netem's tests and (imported by tests/conftest.py) for wiremote's.

No test is rerun when it fails: a real-time test that a busy or stalled host can fail is a
defect of the test (a bound too tight for what it measures), to be fixed, not retried."""

import os

from hypothesis import settings

# Property tests: derandomized in `make test` so CI cannot pass or fail by luck (a bug they find gets an
# @example); `make fuzz` loads the random, longer profile.
settings.register_profile("ci", derandomize=True, database=None, deadline=None, print_blob=True)
settings.register_profile("fuzz", max_examples=20_000, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
