"""The one layer that speaks zenoh: the ``Bus`` (zenoh and in-memory), connecting with retries,
zenoh's client and router configurations, and the deployment's credentials."""
