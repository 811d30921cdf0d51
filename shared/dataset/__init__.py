"""Scene datasets on disk: MCAP files with Foxglove protobuf schemas (see `format.py`)."""

from shared.dataset.reader import DatasetReader
from shared.dataset.scene import CameraView, Demonstration, SceneData
from shared.dataset.writer import DatasetWriter

__all__ = ["CameraView", "DatasetReader", "DatasetWriter", "Demonstration", "SceneData"]
