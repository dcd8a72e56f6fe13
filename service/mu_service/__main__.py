"""``python -m mu_service``: same as the ``mu-service`` command."""

from mu_service.cli import main

raise SystemExit(main())
