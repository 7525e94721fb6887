"""The configs: their schema (structured configs), their checks, and the resolvers conf/ uses."""
