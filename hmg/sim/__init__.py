"""The embedded expert dataset, simulated in MuJoCo: the CMU humanoid (`humanoid`), statics and IK
(`balance`), footstep plans (`gait`), reference behaviours and their families (`clips`), the tracking
expert (`expert`, `tracking`), the collection into MoCapAct's layout (`collect`) and the expert-quality
table (`quality`)."""
