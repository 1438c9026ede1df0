"""The methods of SPEC §8: compiled decision kernels and Python policy objects."""
