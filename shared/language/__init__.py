"""Language for grasping (thesis 5.2): prompts generated from scene records, and CLIP's encoders."""
