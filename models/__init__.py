"""Learned models and controllers: frame tokenizer, trajectory quantizer, GPT world
model, MPC, driving agent. Nothing here knows about the stage DAG."""
