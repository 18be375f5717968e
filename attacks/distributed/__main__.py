"""`python -m attacks.distributed JOB ...` (or under torchrun): the command line is
attacks.cli_distributed, which imports the package; the library never imports it."""

from attacks.cli_distributed import main

raise SystemExit(main())
