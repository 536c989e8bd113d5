# The project's training rules for short budgets (each line marked `departure` in conf/stage/ and conf/model/): a
# cosine learning-rate schedule per stage, the best-validation checkpoint tested and handed on, MANO's global rotation
# taken from joints the regressor also reads out (model.rotation=readout), and the image feature projected to 64
# channels before it is concatenated at each GCN node. `rules=paper` switches to He & Hu's rules.
