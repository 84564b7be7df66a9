"""The query service: heatmaps and targets for mission planners over HTTP (FastAPI + uvicorn)
and Zenoh, its metrics and the page at `/`."""
