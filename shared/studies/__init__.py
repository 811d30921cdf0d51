"""The thesis's experiments as resumable studies (`fedgrasp study NAME`): the federated comparison
(chapter 5.1: federated.py), 1-view vs 3-view backbones (table 3.3: views.py) and the grasp model
variants (tables 3.5/3.6, 4.3/4.4: variants.py), built from the same stages (stages.py) and
report parts (report.py)."""
