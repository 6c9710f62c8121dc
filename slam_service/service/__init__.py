"""slam_service.service (DESIGN.md, Layers)."""
