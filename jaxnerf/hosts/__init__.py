"""The machines runs run on: a private network for a cluster on one of them."""
