"""mu_service: the mu-planner path-planning microservice over Zenoh.

* :mod:`mu_service.planner` - the pure planning core;
* :mod:`mu_service.engine` - the service logic without Zenoh (``Engine.handle``);
* :mod:`mu_service.server` - the Zenoh transport; :mod:`mu_service.cli` - ``mu-service``.
"""

__all__: list[str] = []
