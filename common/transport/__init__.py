"""The one layer that speaks zenoh: the services' ``Bus`` and the read-only tools' ``ViewerBus``
(each zenoh and in-memory), connecting with retries, zenoh's client and router configurations,
and the deployment's credentials."""
