"""Experiments of torch_argmin: the paper's reproduction, benchmarks, examples."""
