"""Frame sources, the suture-strain command line, and Zenoh publishing."""
