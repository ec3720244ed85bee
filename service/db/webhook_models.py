"""Webhook tables (subscriptions and deliveries); filled in by the webhooks work."""
