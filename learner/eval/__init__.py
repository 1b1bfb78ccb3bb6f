"""The evaluation stages: relative pose (``rfp eval``, :mod:`.pose`), homographies
(:mod:`.homography`), structure from motion (:mod:`.sfm`), pictures (:mod:`.viz`)
and the report they share (:mod:`.report`)."""
