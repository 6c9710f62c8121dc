"""slam_service.pipeline (DESIGN.md, Layers)."""
