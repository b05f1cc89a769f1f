"""Latency and throughput of the real loop on 2 cores, with mocked devices."""
