//! The networks: frozen VGG-16 backbone, FCNN and GRU heads, training, model artifacts (under construction).
