"""``python -m sb3_guider.zoo {train,enjoy} ARGS`` (see :mod:`sb3_guider.zoo.cli`)."""

from sb3_guider.zoo.cli import main

raise SystemExit(main())
