"""Datasets (in progress): recorded episodes → downscaled, labelled shards with a manifest."""
