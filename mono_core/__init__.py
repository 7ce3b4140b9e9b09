"""Per-camera suture line and marker tracking (the Martell et al. 2011 pipeline, made fast and robust)."""
