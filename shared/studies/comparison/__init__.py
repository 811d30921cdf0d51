"""The comparison of backbones (`fedgrasp compare`): its stages, federations run as processes,
diagnoses, learning curves and report."""
