"""slam_service.frontend (DESIGN.md, Layers)."""
