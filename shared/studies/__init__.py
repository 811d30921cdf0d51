"""The pool / pool-fed / fed comparison (thesis 5.1.2): data, backbones, evaluations, report."""
