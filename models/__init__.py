"""Data: the MJCF of the gantry and the tank, the built-in scene and sweep files, and the scene schema and loader (``scene``). Imports nothing else of the project."""
