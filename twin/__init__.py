"""The physics: field solver, electronics chain, the MuJoCo model and simulation, the twin and field-model backends, and the model-based electric image."""
