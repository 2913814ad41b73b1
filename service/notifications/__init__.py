"""The notifications room: webhooks told of what a physicist must look at, sent off the job's path."""
