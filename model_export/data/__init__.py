"""Capture data: the synthetic capture set (`synth`), the capture file format, real-take importers
(BVH, AMASS, the COUCH release), the CMU reference take, and reports and pictures of a capture set."""
