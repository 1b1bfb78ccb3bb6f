"""NG-RANSAC's initialisation training (``rfp ngransac-init``): its configuration,
its correspondence sources and the stage."""
