"""Training: datasets from a capture set, the three torch networks (PoseNet, ControlNet, ContactNet),
the training loop and CLIs, the seated styles, and the export to the add-on's numpy model file."""
