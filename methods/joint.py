"""joint: the usual continual-learning upper bound. One offline model trained on every environment's training
sequence at once (pretrain.environments=all), evaluated after every step unchanged: what the network reaches
when nothing has to be learned in sequence or online. No online learning."""
from methods.base import Method
from utils.config import ConfigError


class Joint(Method):
    name = 'joint'
    trains = False

    @staticmethod
    def check_config(cfg: dict) -> None:
        if cfg['pretrain']['environments'] != 'all' and not cfg['pretrain']['checkpoint']:
            raise ConfigError('key pretrain.environments: method joint is the offline upper bound trained on '
                              'every environment; set pretrain.environments=all (configs/table2/joint.yaml does)')
