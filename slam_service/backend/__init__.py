"""slam_service.backend (DESIGN.md, Layers)."""
