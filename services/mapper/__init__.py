"""The mapper service and its mapping core: sparse cell layers, fusion, promotion, scoring and
the fleet map, the per-point reference, baselines and the SQLite map store."""
