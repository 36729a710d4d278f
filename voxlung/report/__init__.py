"""Every file a run writes to be read by people: figures on orthogonal slices
(:mod:`voxlung.report.figures`), the run folder of a breathing cycle
(:mod:`voxlung.report.runfolder`), the end-to-end chain's report
(:mod:`voxlung.report.chain`), the five-line headline both reports open with
(:mod:`voxlung.report.headline`) and the movie (:mod:`voxlung.report.movie`)."""
