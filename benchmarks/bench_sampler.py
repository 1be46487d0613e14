"""Sampler throughput vs numpy / torch baselines; see tempsample_rs.benchmark."""

from tempsample_rs.benchmark import main

if __name__ == "__main__":
    main()
