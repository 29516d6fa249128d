"""Learning behavioural inputs through the projection: data (CEM experts), models, training."""
