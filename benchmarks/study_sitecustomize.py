# Copied by benchmarks/study_cpu.sh into data/study_code/<commit>/sitecustomize.py, beside
# the package extracted at that commit, and imported at start-up through PYTHONPATH: it
# points the editable install at that frozen copy, so that later commits and edits in the
# working tree never reach a running study or its simulator workers.
import os

try:
    import __editable___knonik_torchrl_0_1_0_finder as _finder

    _finder.MAPPING["knonik_torchrl"] = os.path.join(os.path.dirname(__file__), "knonik_torchrl")
except ImportError:
    pass
