DATA_PATH_DICT = {
    "SceneFlowDataset": "/nonexistent/SceneFlow",
}
