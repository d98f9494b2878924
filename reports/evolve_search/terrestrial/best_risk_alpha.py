# Evolved by `guider evolve`: individual g0-0, fitness 0.5850328808922558, metrics {'se': 0.09288042285858224, 'tsr': 0.9, 'cr': 0.017142857142857144, 'act': 33.68176857864358, 'episodes': 20.0, 'seconds': 4.44, 'tuning_trials': 3.0}.
ALPHA = 0.25

def risk_alpha(s):
    return max(0.001, min(1.0, ALPHA))
