"""The dualtrack training of the decision core's policies (TD3), their export to ONNX and their cards: above the
decision core, beside the evaluation harness; torch lives here and nowhere below."""
