"""``python -m jaxcal.train``: train a network (the trainer: :mod:`jaxcal.training.train`)."""

if __name__ == "__main__":
    # --help and a bad argument answer before jax and flax load (seconds on a cold start);
    # main() parses again.
    from jaxcal.training.cli import parse_args

    parse_args()

    from jaxcal.training.train import main

    raise SystemExit(main())
