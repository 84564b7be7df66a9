"""The encoder service: tile embeddings of rovers' frames (open_clip, or the label oracle for
simulated frames), micro-batched across rovers, and text embeddings on a queryable."""
