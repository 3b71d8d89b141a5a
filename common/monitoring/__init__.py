"""Condition monitoring's judgement: the per-revolution analysis, the tooth-fault detector and
its policy, the indicator baselines and their excursions, alert flags, the signals a stream is
analysed on, and which alerts a notifier delivers. Pure; no bus, no clock."""
