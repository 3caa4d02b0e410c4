"""The MoCapAct data format, with neither torch nor MuJoCo: the layout and its constants (`layout`),
clip files and their checks (`h5`), a rollout directory's description and splits (`dataset`), and the
window cache that training reads (`cache`). Our embedded data and the released files share it."""
